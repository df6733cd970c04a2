//! What the two fleets that lease jobs (solver workers, trainers) share: liveness, the
//! heartbeat, handing leases back, losing a silent member; and the periodic sweep of lease
//! expiry and liveness.

use crate::db::now_ms;
use crate::{Coordinator, Error, Result, queue};
use fleet_proto::v1;
use sqlx::{AssertSqlSafe, Sqlite, Transaction};
use std::sync::Arc;
use std::time::Duration;

/// A fleet: its members' table and the table of the jobs they lease.
#[derive(Debug, Clone, Copy)]
pub struct Fleet {
    /// One member, in messages.
    pub member: &'static str,
    members: &'static str,
    jobs: &'static str,
    /// The jobs' column naming the member that holds the lease.
    holder: &'static str,
}

pub const WORKERS: Fleet = Fleet {
    member: "worker",
    members: "workers",
    jobs: "jobs",
    holder: "worker_id",
};

pub const TRAINERS: Fleet = Fleet {
    member: "trainer",
    members: "trainers",
    jobs: "training_jobs",
    holder: "trainer_id",
};

/// An id as the wire carries it; ids are SQLite rowids, so anything above i64 is unknown.
pub fn key(id: u64, what: &str) -> Result<i64> {
    i64::try_from(id).map_err(|_| Error::NotFound(format!("{what} {id}")))
}

impl Fleet {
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
        if released > 0 && self.jobs == TRAINERS.jobs {
            crate::training_queue::prune_uploads(c).await?;
        }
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
    async fn lose_silent(self, tx: &mut Transaction<'_, Sqlite>, silent_since: i64) -> Result<u32> {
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

    /// Leased jobs whose lease ran out before `now` (ms).
    async fn expired(self, tx: &mut Transaction<'_, Sqlite>, now: i64) -> Result<Vec<i64>> {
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

/// How often the sweeper looks for silent workers and overdue leases.
const SWEEP_INTERVAL: Duration = Duration::from_millis(500);

pub async fn run_sweeper(c: Arc<Coordinator>) {
    let mut tick = tokio::time::interval(SWEEP_INTERVAL);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tick.tick().await;
        if let Err(e) = sweep(&c).await {
            tracing::error!(error = %e, "lease sweep failed");
        }
    }
}

/// Declares lost every worker and trainer silent for longer than the worker timeout
/// (releasing its leases without using up attempts), then expires overdue leases of live
/// ones (which does count an attempt: the job, not its holder, is the likely problem).
pub async fn sweep(c: &Coordinator) -> Result<()> {
    let now = now_ms();
    // Workers get a full timeout after a coordinator restart to find it again.
    let silent_since = now - c.config.worker_timeout.as_millis() as i64;
    let mut tx = c.db.write.begin().await?;
    let after_grace = c.started_at_ms < silent_since;
    let mut training_released = 0;
    if after_grace {
        WORKERS.lose_silent(&mut tx, silent_since).await?;
        training_released = TRAINERS.lose_silent(&mut tx, silent_since).await?;
    }
    let expired = WORKERS.expired(&mut tx, now).await?;
    let mut completed = Vec::new();
    if !expired.is_empty() {
        tracing::warn!(jobs = expired.len(), "leases expired");
        completed = queue::add_attempts(c, &mut tx, &expired, "lease expired").await?;
        sqlx::query("UPDATE counters SET value = value + ? WHERE name = 'lease_expiries'")
            .bind(expired.len() as i64)
            .execute(&mut *tx)
            .await?;
    }
    let expired = TRAINERS.expired(&mut tx, now).await?;
    if !expired.is_empty() {
        tracing::warn!(jobs = expired.len(), "training leases expired");
        crate::training_queue::add_attempts(c, &mut tx, &expired, "lease expired").await?;
        training_released += expired.len() as u32;
    }
    tx.commit().await?;
    c.seal_completed(&completed);
    if training_released > 0 {
        crate::training_queue::prune_uploads(c).await?;
    }
    Ok(())
}
