//! Rebase logic (EQUATIONS.md eq. 18): recent rejected position fixes, and whether they agree.

use nalgebra::{Matrix2, Vector2};

/// Largest number of rejected fixes remembered.
pub const MAX_REJECTED: usize = 8;

#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct RejectedFix {
    pub t: f64,
    /// Innovation z − p̂ at the fix's time, m.
    pub nu: Vector2<f64>,
    pub r: Matrix2<f64>,
}

/// The rejected position fixes since the last accepted one (most recent last).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct RejectedFixes {
    items: [RejectedFix; MAX_REJECTED],
    len: usize,
}

impl Default for RejectedFixes {
    fn default() -> Self {
        let empty = RejectedFix { t: 0.0, nu: Vector2::zeros(), r: Matrix2::zeros() };
        Self { items: [empty; MAX_REJECTED], len: 0 }
    }
}

impl RejectedFixes {
    pub fn clear(&mut self) {
        self.len = 0;
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn push(&mut self, f: RejectedFix) {
        if self.len == MAX_REJECTED {
            self.items.copy_within(1.., 0);
            self.len -= 1;
        }
        self.items[self.len] = f;
        self.len += 1;
    }

    /// The last `n` fixes, when there are that many and every pair of them agrees: their
    /// innovations differ by less than `gate` standard deviations of R_i + R_j (eq. 18a).
    pub fn agreeing_tail(&self, n: usize, gate: f64) -> Option<&[RejectedFix]> {
        if n == 0 || self.len < n {
            return None;
        }
        let tail = &self.items[self.len - n..self.len];
        for i in 0..n {
            for j in i + 1..n {
                let d = tail[i].nu - tail[j].nu;
                let s = tail[i].r + tail[j].r;
                let chol = s.cholesky()?;
                if d.dot(&chol.solve(&d)) > gate * gate {
                    return None;
                }
            }
        }
        Some(tail)
    }
}
