//! The per-run event log (its SQL: `store/sql/events.rs`): what the event streams replay
//! and follow, and the progress samples a sweep's summary is computed from.

use shearflow_protocol::{LogEvent, ProgressSample};

use super::{LeaseState, Result, Store, read, write_tx};

/// One stored event.
#[derive(Debug, Clone, PartialEq)]
pub struct StoredEvent {
    /// Per-run sequence number (the SSE id).
    pub seq: i64,
    /// The event.
    pub event: LogEvent,
}

impl Store {
    /// Stores progress samples under a lease.
    pub async fn progress(
        &self,
        run_id: i64,
        token: &str,
        samples: &[ProgressSample],
    ) -> Result<LeaseState> {
        let (token, samples) = (token.to_owned(), samples.to_vec());
        write_tx!(self, |tx, sql| {
            let now = crate::clock::now_ms();
            let lease = sql::queue::fenced(tx, run_id, &token, now).await?;
            sql::events::append_progress_in(tx, run_id, &samples, now).await?;
            Ok(lease)
        })
    }

    /// Up to `limit` events of a run after `after_seq`, in order.
    pub async fn events_after(
        &self,
        run_id: i64,
        after_seq: i64,
        limit: u32,
    ) -> Result<Vec<StoredEvent>> {
        read!(self, |pool, sql| {
            sql::events::events_after(pool, run_id, after_seq, limit).await
        })
    }

    /// The newest event of a run's log (none before it was submitted).
    pub async fn last_event(&self, run_id: i64) -> Result<Option<StoredEvent>> {
        read!(self, |pool, sql| sql::events::last_event(pool, run_id)
            .await)
    }

    /// Every progress sample of a run's log, in the order stored.
    pub async fn progress_samples(&self, run_id: i64) -> Result<Vec<ProgressSample>> {
        read!(self, |pool, sql| sql::events::progress_samples(
            pool, run_id
        )
        .await)
    }
}
