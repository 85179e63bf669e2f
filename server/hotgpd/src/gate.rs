//! Global bounds on concurrent work: a [`Gate`] of slots with a bounded waiting line
//! (rollouts), and the [`FitSlots`] bookkeeping that queues models waiting to fit.
//!
//! Both answer BUSY instead of queueing without bound: a request past the line gets a
//! typed error at once and the caller may retry.

use std::collections::VecDeque;
use std::sync::{Condvar, Mutex, MutexGuard};

use crate::error::ServiceError;
use crate::pb::ErrorCode;

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

#[derive(Debug, Default)]
struct GateState {
    running: usize,
    waiting: usize,
}

/// At most `slots` holders at once, at most `line` more waiting for a slot.
#[derive(Debug)]
pub struct Gate {
    what: &'static str,
    slots: usize,
    line: usize,
    state: Mutex<GateState>,
    freed: Condvar,
}

/// A held slot of a [`Gate`]; dropping it frees the slot.
#[derive(Debug)]
pub struct Permit<'g> {
    gate: &'g Gate,
}

impl Gate {
    /// A gate named `what` (for the BUSY message) with `slots ≥ 1` slots and a waiting
    /// line of `line`.
    pub fn new(what: &'static str, slots: usize, line: usize) -> Self {
        Self {
            what,
            slots: slots.max(1),
            line,
            state: Mutex::new(GateState::default()),
            freed: Condvar::new(),
        }
    }

    /// A slot: at once if one is free, after waiting in line if the line has room, else
    /// BUSY.
    pub fn enter(&self) -> Result<Permit<'_>, ServiceError> {
        let mut s = lock(&self.state);
        if s.running >= self.slots {
            if s.waiting >= self.line {
                return Err(ServiceError::new(
                    ErrorCode::Busy,
                    format!(
                        "{} {} running and {} waiting (the most this server allows); retry later",
                        s.running, self.what, s.waiting
                    ),
                ));
            }
            s.waiting += 1;
            while s.running >= self.slots {
                s = self.freed.wait(s).unwrap_or_else(|p| p.into_inner());
            }
            s.waiting -= 1;
        }
        s.running += 1;
        Ok(Permit { gate: self })
    }

    /// `(running, waiting)` now.
    pub fn load(&self) -> (usize, usize) {
        let s = lock(&self.state);
        (s.running, s.waiting)
    }
}

impl Drop for Permit<'_> {
    fn drop(&mut self) {
        let mut s = lock(&self.gate.state);
        s.running -= 1;
        drop(s);
        self.gate.freed.notify_one();
    }
}

/// Fit slots over all models: which models wait for one. The fit of one model runs on a
/// worker thread that holds a slot; when its model has nothing left to fit it takes the
/// next waiting model, or frees the slot.
#[derive(Debug)]
pub struct FitSlots<M> {
    slots: usize,
    line: usize,
    state: Mutex<(usize, VecDeque<M>)>,
}

/// What [`FitSlots::admit`] decided.
#[derive(Debug, PartialEq, Eq)]
pub enum Admission {
    /// A slot is the caller's: start a worker.
    Run,
    /// The model waits in line; a worker will take it.
    Queued,
    /// No slot and no room in line.
    Busy,
}

impl<M> FitSlots<M> {
    pub fn new(slots: usize, line: usize) -> Self {
        Self {
            slots: slots.max(1),
            line,
            state: Mutex::new((0, VecDeque::new())),
        }
    }

    /// A model wants to fit (it has no worker yet).
    pub fn admit(&self, model: M) -> Admission {
        let mut s = lock(&self.state);
        if s.0 < self.slots {
            s.0 += 1;
            Admission::Run
        } else if s.1.len() < self.line {
            s.1.push_back(model);
            Admission::Queued
        } else {
            Admission::Busy
        }
    }

    /// A worker is done with its model: the next waiting model for it, or `None` (the
    /// slot is freed and the worker must exit).
    pub fn next(&self) -> Option<M> {
        let mut s = lock(&self.state);
        let next = s.1.pop_front();
        if next.is_none() {
            s.0 -= 1;
        }
        next
    }

    /// `(running, waiting)` now.
    pub fn load(&self) -> (usize, usize) {
        let s = lock(&self.state);
        (s.0, s.1.len())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    #[test]
    fn a_full_gate_with_a_full_line_is_busy_and_frees_in_order() {
        let gate = Arc::new(Gate::new("rollouts", 2, 1));
        let a = gate.enter().unwrap();
        let _b = gate.enter().unwrap();
        assert_eq!(gate.load(), (2, 0));
        let (tx, rx) = std::sync::mpsc::channel();
        let g = Arc::clone(&gate);
        let waiter = std::thread::spawn(move || {
            let _p = g.enter().unwrap();
            tx.send(()).unwrap();
        });
        while gate.load().1 == 0 {
            std::thread::yield_now();
        }
        assert!(rx.try_recv().is_err(), "the third waits");
        assert_eq!(gate.enter().unwrap_err().code, ErrorCode::Busy, "the fourth is BUSY");
        drop(a);
        rx.recv().unwrap();
        waiter.join().unwrap();
        assert_eq!(gate.load(), (1, 0));
        let no_line = Gate::new("rollouts", 1, 0);
        let _p = no_line.enter().unwrap();
        assert_eq!(no_line.enter().unwrap_err().code, ErrorCode::Busy);
    }

    #[test]
    fn fit_slots_run_queue_then_refuse() {
        let slots = FitSlots::new(1, 2);
        assert_eq!(slots.admit("a"), Admission::Run);
        assert_eq!(slots.admit("b"), Admission::Queued);
        assert_eq!(slots.admit("c"), Admission::Queued);
        assert_eq!(slots.admit("d"), Admission::Busy);
        assert_eq!(slots.load(), (1, 2));
        assert_eq!(slots.next(), Some("b"));
        assert_eq!(slots.next(), Some("c"));
        assert_eq!(slots.next(), None);
        assert_eq!(slots.load(), (0, 0));
        assert_eq!(slots.admit("d"), Admission::Run);
    }
}
