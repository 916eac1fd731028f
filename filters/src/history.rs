//! Fixed-capacity, allocation-free ring buffer of past inputs with the state after each, for
//! fusing delayed and out-of-order measurements at their own time (EQUATIONS.md eq. 19).

use crate::measurement::Input;
use crate::state::Snapshot;

#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Record {
    pub input: Input,
    pub after: Snapshot,
}

/// Records in time order (by fuse time), oldest first.
#[derive(Debug, Clone)]
pub(crate) struct History<const H: usize> {
    buf: [Option<Record>; H],
    head: usize,
    len: usize,
}

impl<const H: usize> History<H> {
    pub fn new() -> Self {
        Self { buf: [None; H], head: 0, len: 0 }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_full(&self) -> bool {
        self.len == H
    }

    fn slot(&self, i: usize) -> usize {
        (self.head + i) % H
    }

    pub fn get(&self, i: usize) -> &Record {
        self.buf[self.slot(i)].as_ref().expect("index below len holds a record")
    }

    pub fn get_mut(&mut self, i: usize) -> &mut Record {
        let s = self.slot(i);
        self.buf[s].as_mut().expect("index below len holds a record")
    }

    /// Removes and returns the oldest record.
    pub fn pop_front(&mut self) -> Option<Record> {
        if self.len == 0 {
            return None;
        }
        let r = self.buf[self.head].take();
        self.head = (self.head + 1) % H;
        self.len -= 1;
        r
    }

    /// Inserts at position `i` (0 = oldest), shifting the newer ones. Needs `!is_full()`.
    pub fn insert(&mut self, i: usize, rec: Record) {
        debug_assert!(self.len < H && i <= self.len);
        let mut j = self.len;
        while j > i {
            let from = self.slot(j - 1);
            let to = self.slot(j);
            self.buf[to] = self.buf[from];
            j -= 1;
        }
        let s = self.slot(i);
        self.buf[s] = Some(rec);
        self.len += 1;
    }

    /// Index of the newest record whose fuse time is ≤ t.
    pub fn last_at_or_before(&self, t: f64) -> Option<usize> {
        (0..self.len).rev().find(|&i| self.get(i).input.t() <= t)
    }

    /// Number of records whose fuse time is ≤ t, from index `from` on (the insertion point of
    /// a new record at t: after those of equal time, which arrived earlier).
    pub fn insertion_point(&self, from: usize, t: f64) -> usize {
        let mut i = from;
        while i < self.len && self.get(i).input.t() <= t {
            i += 1;
        }
        i
    }
}
