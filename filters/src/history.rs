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
    /// Slots outside [head, head + len) hold stale records that are never read.
    buf: [Record; H],
    head: usize,
    len: usize,
}

impl<const H: usize> History<H> {
    /// An empty history; `fill` initialises the slots (any record: they are not read).
    pub fn new(fill: Record) -> Self {
        Self { buf: [fill; H], head: 0, len: 0 }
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
        debug_assert!(i < self.len);
        &self.buf[self.slot(i)]
    }

    pub fn get_mut(&mut self, i: usize) -> &mut Record {
        debug_assert!(i < self.len);
        let s = self.slot(i);
        &mut self.buf[s]
    }

    /// Removes the oldest record and returns a reference to it (valid until the next insert).
    pub fn pop_front(&mut self) -> Option<&Record> {
        if self.len == 0 {
            return None;
        }
        let h = self.head;
        self.head = (self.head + 1) % H;
        self.len -= 1;
        Some(&self.buf[h])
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
        self.buf[s] = rec;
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
