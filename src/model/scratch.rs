//! Gradient buffers the backward pass takes every step, kept between steps.
//!
//! A training step's backward pass needs a dozen `N x 256` to `N x 1024` buffers (100 MB and
//! more for a batch of 32 images), the same sizes every step. Allocated afresh, each one above
//! glibc's largest mmap threshold (32 MiB) is mapped, zeroed page by page by the kernel on
//! first touch and unmapped again: 6% of a step. A [`Scratch`] comes from this thread's pool
//! instead and goes back to it when dropped, and the caller says whether it needs zeros
//! ([`Scratch::zeroed`]) or writes every value itself ([`Scratch::overwritten`]).

use std::cell::RefCell;
use std::ops::{Deref, DerefMut};

/// The most a thread's pool keeps, in values (2 GiB of f32): at the recipe's batch of 32 images
/// it keeps under 1 GiB (a step's peak RSS grew by 0.45 GB); beyond this, dropped buffers are
/// freed.
const POOL_MAX_VALUES: usize = 1 << 29;

thread_local! {
    static POOL: RefCell<Vec<Vec<f32>>> = const { RefCell::new(Vec::new()) };
}

/// A buffer of `f32` from this thread's pool, returned to it on drop.
pub struct Scratch(Vec<f32>);

impl Scratch {
    /// `len` values left as their last user left them: for a buffer the caller writes in full
    /// before reading any of it.
    pub fn overwritten(len: usize) -> Scratch {
        let mut buf = POOL.with(|pool| take(&mut pool.borrow_mut(), len)).unwrap_or_default();
        // within the capacity this writes only the values past the old length
        buf.resize(len, 0.0);
        Scratch(buf)
    }

    /// `len` zeros.
    pub fn zeroed(len: usize) -> Scratch {
        let mut s = Scratch::overwritten(len);
        super::kernels::zero_par(&mut s.0);
        s
    }
}

/// The pooled buffer that fits `len` most tightly (an exact fit first: a step asks for the same
/// sizes in the same order every time), taken out of the pool.
fn take(pool: &mut Vec<Vec<f32>>, len: usize) -> Option<Vec<f32>> {
    let best = pool
        .iter()
        .enumerate()
        .filter(|(_, b)| b.capacity() >= len)
        .min_by_key(|(_, b)| (b.capacity() != len, b.capacity()))
        .map(|(i, _)| i)?;
    Some(pool.swap_remove(best))
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let buf = std::mem::take(&mut self.0);
        if buf.capacity() == 0 {
            return;
        }
        // try_with: a thread being torn down has no pool left, and the buffer is simply freed
        let _ = POOL.try_with(|pool| {
            let mut pool = pool.borrow_mut();
            let kept: usize = pool.iter().map(Vec::capacity).sum();
            if kept + buf.capacity() <= POOL_MAX_VALUES {
                pool.push(buf);
            }
        });
    }
}

impl Deref for Scratch {
    type Target = [f32];
    fn deref(&self) -> &[f32] {
        &self.0
    }
}

impl DerefMut for Scratch {
    fn deref_mut(&mut self) -> &mut [f32] {
        &mut self.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zeroed_is_zero_after_reuse_and_overwritten_reuses_the_buffer() {
        let ptr = {
            let mut a = Scratch::zeroed(1000);
            assert!(a.iter().all(|&v| v == 0.0));
            a.fill(7.0);
            a.as_ptr()
        };
        // the same size again: the same buffer, its values as left
        let b = Scratch::overwritten(1000);
        assert_eq!(b.as_ptr(), ptr);
        assert!(b.iter().all(|&v| v == 7.0));
        drop(b);
        let c = Scratch::zeroed(1000);
        assert!(c.iter().all(|&v| v == 0.0));
        // a larger request than any pooled buffer gets one of its own
        let d = Scratch::overwritten(1500);
        assert_eq!(d.len(), 1500);
        assert_ne!(d.as_ptr(), c.as_ptr());
    }

    #[test]
    fn the_tightest_fit_is_taken() {
        let mut pool = vec![vec![0f32; 10], vec![0f32; 30], vec![0f32; 20]];
        assert_eq!(take(&mut pool, 20).map(|b| b.capacity()), Some(20));
        assert_eq!(take(&mut pool, 15).map(|b| b.capacity()), Some(30));
        assert_eq!(take(&mut pool, 15), None);
        assert_eq!(pool.len(), 1);
    }
}
