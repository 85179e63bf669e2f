//! Fit coalescing: at most one fit per model runs at a time; requests that arrive while it
//! runs wait, and all of them are answered by the one next fit, which starts after the
//! current one and so sees every transition committed before any of them.
//!
//! This is only the bookkeeping (under the model's mutex); the worker thread that runs the
//! fits lives in `service`.

/// Waiters of one model's fits.
#[derive(Debug)]
pub struct FitQueue<W> {
    running: bool,
    waiting: Vec<W>,
}

impl<W> Default for FitQueue<W> {
    fn default() -> Self {
        Self {
            running: false,
            waiting: Vec::new(),
        }
    }
}

impl<W> FitQueue<W> {
    /// Queues a request. Returns true when no worker runs: the caller must start one.
    #[must_use]
    pub fn push(&mut self, waiter: W) -> bool {
        self.waiting.push(waiter);
        let start = !self.running;
        self.running = true;
        start
    }

    /// For the worker, between fits: every request waiting now (answered by the next fit),
    /// or `None` when there is none, in which case the worker must exit (a later `push`
    /// starts a new one).
    pub fn next_batch(&mut self) -> Option<Vec<W>> {
        if self.waiting.is_empty() {
            self.running = false;
            None
        } else {
            Some(std::mem::take(&mut self.waiting))
        }
    }

    /// Whether a worker is fitting (or about to).
    pub fn is_running(&self) -> bool {
        self.running
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn coalesces_requests_that_wait() {
        let mut q = FitQueue::default();
        assert!(!q.is_running());
        assert!(q.push(1), "the first request starts a worker");
        assert!(q.is_running());
        assert_eq!(q.next_batch(), Some(vec![1]));
        // While fit 1 runs, three requests arrive: no new worker, one fit answers all.
        assert!(!q.push(2));
        assert!(!q.push(3));
        assert!(!q.push(4));
        assert_eq!(q.next_batch(), Some(vec![2, 3, 4]));
        assert!(q.is_running());
        // The worker finds nothing more and stops; the next request starts a new one.
        assert_eq!(q.next_batch(), None);
        assert!(!q.is_running());
        assert!(q.push(5));
        assert_eq!(q.next_batch(), Some(vec![5]));
        assert_eq!(q.next_batch(), None);
    }
}
