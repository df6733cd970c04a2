//! Lease expiry and worker and trainer liveness, swept periodically.

use crate::db::now_ms;
use crate::{Coordinator, Result, queue};
use std::sync::Arc;
use std::time::Duration;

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

/// Declares lost every worker silent for longer than the worker timeout (releasing its
/// leases without using up attempts), then expires overdue leases of live workers (which
/// does count an attempt: the job, not the worker, is the likely problem).
pub async fn sweep(c: &Coordinator) -> Result<()> {
    let now = now_ms();
    // Workers get a full timeout after a coordinator restart to find it again.
    let silent_since = now - c.config.worker_timeout.as_millis() as i64;
    let mut tx = c.db.write.begin().await?;
    let after_grace = c.started_at_ms < silent_since;
    let lost: Vec<i64> = if after_grace {
        sqlx::query_scalar("SELECT id FROM workers WHERE state = 'alive' AND last_poll_at < ?")
            .bind(silent_since)
            .fetch_all(&mut *tx)
            .await?
    } else {
        Vec::new()
    };
    for &worker_id in &lost {
        let released = queue::release_worker(&mut tx, worker_id, "lost").await?;
        tracing::warn!(
            worker_id,
            released,
            "worker lost; its leases are back in the queue"
        );
    }
    let expired: Vec<i64> =
        sqlx::query_scalar("SELECT id FROM jobs WHERE state = 'leased' AND lease_expires_at < ?")
            .bind(now)
            .fetch_all(&mut *tx)
            .await?;
    let mut completed = Vec::new();
    if !expired.is_empty() {
        tracing::warn!(jobs = expired.len(), "leases expired");
        completed = queue::add_attempts(c, &mut tx, &expired, "lease expired").await?;
        sqlx::query("UPDATE counters SET value = value + ? WHERE name = 'lease_expiries'")
            .bind(expired.len() as i64)
            .execute(&mut *tx)
            .await?;
    }
    crate::training_queue::sweep(c, &mut tx, after_grace.then_some(silent_since), now).await?;
    tx.commit().await?;
    c.seal_completed(&completed);
    Ok(())
}
