//! Per-run change notification for the SSE followers: when a run's event log grows, only the
//! followers of that run are woken (a broadcast of every run's changes woke every follower for
//! every write: 200 followers, 200 wake-ups per submission).
//!
//! A follower takes its [`RunWatch`] *before* it reads the log: a change after that is never
//! missed (a `watch` receiver remembers that the value was sent since it last looked).

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use tokio::sync::watch;

/// The runs someone follows, each with its channel and number of followers.
#[derive(Debug, Default)]
pub(crate) struct RunWatchers {
    runs: Mutex<HashMap<i64, (watch::Sender<()>, usize)>>,
}

impl RunWatchers {
    /// Starts following `run_id`.
    pub(crate) fn watch(self: &Arc<Self>, run_id: i64) -> RunWatch {
        let mut runs = self.runs.lock().expect("watchers lock");
        let entry = runs
            .entry(run_id)
            .or_insert_with(|| (watch::channel(()).0, 0));
        entry.1 += 1;
        RunWatch {
            changes: entry.0.subscribe(),
            run_id,
            watchers: self.clone(),
        }
    }

    /// Every followed run may have changed (notifications from other servers were lost):
    /// wakes every follower, which reads its run's log again.
    pub(crate) fn changed_all(&self) {
        for (tx, _) in self.runs.lock().expect("watchers lock").values() {
            tx.send_replace(());
        }
    }

    /// The log of `run_id` grew: wakes its followers (none: nothing to do).
    pub(crate) fn changed(&self, run_id: i64) {
        if let Some((tx, _)) = self.runs.lock().expect("watchers lock").get(&run_id) {
            tx.send_replace(());
        }
    }
}

/// One follower's subscription to one run.
#[derive(Debug)]
pub(crate) struct RunWatch {
    changes: watch::Receiver<()>,
    run_id: i64,
    watchers: Arc<RunWatchers>,
}

impl RunWatch {
    /// Resolves at the next change of the run after the last call (at once if there was one
    /// since).
    pub(crate) async fn changed(&mut self) {
        // The sender lives in the map while this receiver exists, so this cannot fail.
        let _ = self.changes.changed().await;
    }
}

impl Drop for RunWatch {
    fn drop(&mut self) {
        let mut runs = self.watchers.runs.lock().expect("watchers lock");
        if let Some(entry) = runs.get_mut(&self.run_id) {
            entry.1 -= 1;
            if entry.1 == 0 {
                runs.remove(&self.run_id);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn a_change_wakes_only_its_followers_and_is_never_missed() {
        let watchers = Arc::new(RunWatchers::default());
        let mut a = watchers.watch(1);
        let mut b = watchers.watch(2);
        // A change before the wait is remembered.
        watchers.changed(1);
        tokio::time::timeout(std::time::Duration::from_secs(1), a.changed())
            .await
            .expect("woken");
        // Another run's change does not wake this one.
        watchers.changed(1);
        assert!(
            tokio::time::timeout(std::time::Duration::from_millis(20), b.changed())
                .await
                .is_err()
        );
        watchers.changed_all();
        tokio::time::timeout(std::time::Duration::from_secs(1), b.changed())
            .await
            .expect("every follower woken");
        drop((a, b));
        assert!(
            watchers.runs.lock().unwrap().is_empty(),
            "entries go with their followers"
        );
        watchers.changed(1);
    }
}
