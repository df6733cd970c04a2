//! The lease table, generic over the two fleets that lease jobs (solver workers and their
//! `jobs`, trainers and their `training_jobs`): registration, liveness and the heartbeat,
//! the current-lease check, handing leases back, losing a silent member, expiry and the
//! attempt budget. What a job that runs out of attempts means is each queue's own
//! (`solver_queue`, `training_queue`); the periodic sweep that applies both is
//! `lifecycle`'s.

use crate::store::{Db, now_ms};
use crate::{Coordinator, Error, Result};
use fleet_proto::v1;
use sqlx::{AssertSqlSafe, Sqlite, Transaction};

/// A fleet: its members' table and the table of the jobs they lease.
#[derive(Debug, Clone, Copy)]
pub struct Fleet {
    /// One member, in messages.
    pub member: &'static str,
    /// One job, in messages.
    pub job: &'static str,
    members: &'static str,
    jobs: &'static str,
    /// The jobs' column naming the member that holds the lease.
    holder: &'static str,
    /// The jobs' column naming what they belong to (a dataset, a sweep).
    owner: &'static str,
}

pub const WORKERS: Fleet = Fleet {
    member: "worker",
    job: "job",
    members: "workers",
    jobs: "jobs",
    holder: "worker_id",
    owner: "dataset_id",
};

pub const TRAINERS: Fleet = Fleet {
    member: "trainer",
    job: "training job",
    members: "trainers",
    jobs: "training_jobs",
    holder: "trainer_id",
    owner: "sweep_id",
};

/// An id as the wire carries it; ids are SQLite rowids, so anything above i64 is unknown.
pub fn key(id: u64, what: &str) -> Result<i64> {
    i64::try_from(id).map_err(|_| Error::NotFound(format!("{what} {id}")))
}

/// One failed attempt counted against a job.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Attempt {
    pub job_id: i64,
    /// The budget is spent: the job is `failed` rather than back in the queue.
    pub failed: bool,
    pub attempts: u32,
}

impl Fleet {
    /// A new member id; or, for a host and instance already registered (the same process
    /// registering again after a coordinator restart or an outage), that member's id, alive
    /// again, so it is counted once and its late results still match their leases.
    /// `attributes` are the fleet's own columns (literals), set either way.
    pub async fn register(
        self,
        tx: &mut Transaction<'_, Sqlite>,
        host: &str,
        threads: u32,
        instance: &str,
        attributes: &[(&'static str, &str)],
    ) -> Result<i64> {
        let now = now_ms();
        let known: Option<i64> = if instance.is_empty() {
            None
        } else {
            let sql = format!(
                "SELECT id FROM {} WHERE host = ? AND instance = ? ORDER BY id DESC",
                self.members
            );
            sqlx::query_scalar(AssertSqlSafe(sql))
                .bind(host)
                .bind(instance)
                .fetch_optional(&mut **tx)
                .await?
        };
        let id = match known {
            Some(id) => {
                let sql = format!(
                    "UPDATE {} SET threads = ?, state = 'alive', last_poll_at = ? WHERE id = ?",
                    self.members
                );
                sqlx::query(AssertSqlSafe(sql))
                    .bind(threads as i64)
                    .bind(now)
                    .bind(id)
                    .execute(&mut **tx)
                    .await?;
                id
            }
            None => {
                let columns: String = attributes.iter().map(|(c, _)| format!(", {c}")).collect();
                let values = ", ?".repeat(attributes.len());
                let sql = format!(
                    "INSERT INTO {} (host, threads, state, registered_at, last_poll_at, instance{columns}) \
                     VALUES (?, ?, 'alive', ?, ?, NULLIF(?, ''){values}) RETURNING id",
                    self.members
                );
                let mut q = sqlx::query_scalar(AssertSqlSafe(sql))
                    .bind(host)
                    .bind(threads as i64)
                    .bind(now)
                    .bind(now)
                    .bind(instance);
                for (_, value) in attributes {
                    q = q.bind(*value);
                }
                return Ok(q.fetch_one(&mut **tx).await?);
            }
        };
        for (column, value) in attributes {
            let sql = format!("UPDATE {} SET {column} = ? WHERE id = ?", self.members);
            sqlx::query(AssertSqlSafe(sql))
                .bind(*value)
                .bind(id)
                .execute(&mut **tx)
                .await?;
        }
        Ok(id)
    }

    /// Refuses anything but the current lease of a live member (404 for an unknown job, 409
    /// for a lease that is not current): a stale member must not overwrite the work of the
    /// one that holds the job now. Returns the member's and the job's ids.
    pub async fn current_lease(
        self,
        tx: &mut Transaction<'_, Sqlite>,
        member_id: u64,
        job_id: u64,
        lease_id: u64,
    ) -> Result<(i64, i64)> {
        let member_id = key(member_id, self.member)?;
        let job_id = key(job_id, self.job)?;
        self.check_alive(tx, member_id).await?;
        let sql = format!(
            "SELECT state, lease_id, {} FROM {} WHERE id = ?",
            self.holder, self.jobs
        );
        let job: Option<(String, i64, Option<i64>)> = sqlx::query_as(AssertSqlSafe(sql))
            .bind(job_id)
            .fetch_optional(&mut **tx)
            .await?;
        let Some((state, current, holder)) = job else {
            return Err(Error::NotFound(format!("{} {job_id}", self.job)));
        };
        if state != "leased" || current as u64 != lease_id || holder != Some(member_id) {
            return Err(Error::Conflict(format!(
                "lease {lease_id} of {} {job_id} is not current (job is {state}, lease {current})",
                self.job
            )));
        }
        Ok((member_id, job_id))
    }

    /// Counts one failed attempt for each job: back to the queue, or, with `max_attempts`
    /// spent, `failed`.
    pub async fn add_attempts(
        self,
        tx: &mut Transaction<'_, Sqlite>,
        job_ids: &[i64],
        reason: &str,
        max_attempts: u32,
    ) -> Result<Vec<Attempt>> {
        let sql = format!(
            "UPDATE {jobs} SET attempts = attempts + 1, last_error = ?, {holder} = NULL, \
             lease_expires_at = NULL, state = CASE WHEN attempts + 1 >= ? THEN 'failed' ELSE 'queued' END \
             WHERE id = ? RETURNING state, attempts",
            jobs = self.jobs,
            holder = self.holder
        );
        let mut attempts = Vec::with_capacity(job_ids.len());
        for &job_id in job_ids {
            let (state, count): (String, i64) = sqlx::query_as(AssertSqlSafe(sql.clone()))
                .bind(reason)
                .bind(max_attempts as i64)
                .bind(job_id)
                .fetch_one(&mut **tx)
                .await?;
            attempts.push(Attempt {
                job_id,
                failed: state == "failed",
                attempts: count as u32,
            });
        }
        Ok(attempts)
    }

    /// Refuses members that are unknown or were declared lost or gone: they must register
    /// again, since their leases were already released.
    pub async fn check_alive(self, tx: &mut Transaction<'_, Sqlite>, id: i64) -> Result<()> {
        let sql = format!("SELECT state FROM {} WHERE id = ?", self.members);
        let state: Option<String> = sqlx::query_scalar(AssertSqlSafe(sql))
            .bind(id)
            .fetch_optional(&mut **tx)
            .await?;
        match state.as_deref() {
            None => Err(Error::NotFound(format!("{} {id}", self.member))),
            Some("alive") => Ok(()),
            Some(s) => Err(Error::Conflict(format!(
                "{} {id} is {s} and its leases were released; register again",
                self.member
            ))),
        }
    }

    /// A poll from a live member: its heartbeat.
    pub async fn heartbeat(
        self,
        tx: &mut Transaction<'_, Sqlite>,
        id: i64,
        now: i64,
    ) -> Result<()> {
        self.check_alive(tx, id).await?;
        let sql = format!("UPDATE {} SET last_poll_at = ? WHERE id = ?", self.members);
        sqlx::query(AssertSqlSafe(sql))
            .bind(now)
            .bind(id)
            .execute(&mut **tx)
            .await?;
        Ok(())
    }

    /// Hands leases back without using up attempts. Leases that are stale (the job moved on)
    /// are skipped, not errors: the hand-back races with expiry by nature. `leaving`: the
    /// member goes too, with all its other leases.
    pub async fn release(
        self,
        c: &Coordinator,
        member_id: u64,
        leases: &[v1::JobLease],
        leaving: bool,
    ) -> Result<u32> {
        let member_id = key(member_id, self.member)?;
        let mut tx = c.db.write.begin().await?;
        self.check_alive(&mut tx, member_id).await?;
        let sql = format!(
            "UPDATE {jobs} SET state = 'queued', {holder} = NULL, lease_expires_at = NULL \
             WHERE id = ? AND lease_id = ? AND {holder} = ? AND state = 'leased'",
            jobs = self.jobs,
            holder = self.holder
        );
        let mut released = 0;
        for lease in leases {
            let (Ok(job_id), Ok(lease_id)) =
                (i64::try_from(lease.job_id), i64::try_from(lease.lease_id))
            else {
                continue;
            };
            released += sqlx::query(AssertSqlSafe(sql.clone()))
                .bind(job_id)
                .bind(lease_id)
                .bind(member_id)
                .execute(&mut *tx)
                .await?
                .rows_affected() as u32;
        }
        if leaving {
            released += self.release_member(&mut tx, member_id, "left").await?;
        }
        tx.commit().await?;
        Ok(released)
    }

    /// Marks a member lost or left and returns all its leases to the queue at once; a job
    /// lost with its holder keeps its attempt budget.
    pub async fn release_member(
        self,
        tx: &mut Transaction<'_, Sqlite>,
        id: i64,
        state: &str,
    ) -> Result<u32> {
        let sql = format!("UPDATE {} SET state = ? WHERE id = ?", self.members);
        sqlx::query(AssertSqlSafe(sql))
            .bind(state)
            .bind(id)
            .execute(&mut **tx)
            .await?;
        let sql = format!(
            "UPDATE {jobs} SET state = 'queued', {holder} = NULL, lease_expires_at = NULL \
             WHERE {holder} = ? AND state = 'leased'",
            jobs = self.jobs,
            holder = self.holder
        );
        Ok(sqlx::query(AssertSqlSafe(sql))
            .bind(id)
            .execute(&mut **tx)
            .await?
            .rows_affected() as u32)
    }

    /// Declares lost every live member silent since `silent_since` (ms), releasing its
    /// leases; returns how many leases that released.
    pub async fn lose_silent(
        self,
        tx: &mut Transaction<'_, Sqlite>,
        silent_since: i64,
    ) -> Result<u32> {
        let sql = format!(
            "SELECT id FROM {} WHERE state = 'alive' AND last_poll_at < ?",
            self.members
        );
        let lost: Vec<i64> = sqlx::query_scalar(AssertSqlSafe(sql))
            .bind(silent_since)
            .fetch_all(&mut **tx)
            .await?;
        let mut all = 0;
        for id in lost {
            let released = self.release_member(tx, id, "lost").await?;
            all += released;
            tracing::warn!(
                fleet = self.members,
                id,
                released,
                "{} lost; its leases are back in the queue",
                self.member
            );
        }
        Ok(all)
    }

    /// (state, members, their threads) for each state members are in.
    pub async fn census(self, db: &Db) -> Result<Vec<(String, i64, i64)>> {
        let sql = format!(
            "SELECT state, COUNT(*), SUM(threads) FROM {} GROUP BY state",
            self.members
        );
        Ok(sqlx::query_as(AssertSqlSafe(sql))
            .fetch_all(&db.read)
            .await?)
    }

    /// Cancels the queued and leased jobs of one dataset (workers) or sweep (trainers); a
    /// late result for one of them is then refused as not current.
    pub async fn cancel_open(self, tx: &mut Transaction<'_, Sqlite>, owner_id: i64) -> Result<()> {
        let sql = format!(
            "UPDATE {} SET state = 'cancelled' WHERE {} = ? AND state IN ('queued', 'leased')",
            self.jobs, self.owner
        );
        sqlx::query(AssertSqlSafe(sql))
            .bind(owner_id)
            .execute(&mut **tx)
            .await?;
        Ok(())
    }

    /// Leased jobs whose lease ran out before `now` (ms).
    pub async fn expired(self, tx: &mut Transaction<'_, Sqlite>, now: i64) -> Result<Vec<i64>> {
        let sql = format!(
            "SELECT id FROM {} WHERE state = 'leased' AND lease_expires_at < ?",
            self.jobs
        );
        Ok(sqlx::query_scalar(AssertSqlSafe(sql))
            .bind(now)
            .fetch_all(&mut **tx)
            .await?)
    }
}
