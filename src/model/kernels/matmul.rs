//! The matrix products of the forward and backward passes, with one safe API each: row-major
//! views over slices, the parallel policy, and the row-blocked product with a fused epilogue.
//! faer computes the products; these helpers decide how they are split across threads.

use super::{bf16, Precision};
use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;

/// `dst (+)= alpha * a @ b` in `prec`'s arithmetic: faer's product for f32, [`bf16::matmul`]
/// for bf16 (the same arguments and meaning as faer's `matmul`).
#[inline]
pub fn matmul(
    prec: Precision,
    dst: MatMut<'_, f32>,
    accum: Accum,
    a: MatRef<'_, f32>,
    b: MatRef<'_, f32>,
    alpha: f32,
    par: Par,
) {
    match prec {
        Precision::F32 => faer::linalg::matmul::matmul(dst, accum, a, b, alpha, par),
        Precision::Bf16 => bf16::matmul(dst, accum, a, b, alpha, par),
    }
}

/// A row-major `rows x cols` view.
#[inline]
pub fn rm(s: &[f32], rows: usize, cols: usize) -> MatRef<'_, f32> {
    MatRef::from_row_major_slice(&s[..rows * cols], rows, cols)
}

/// A mutable row-major `rows x cols` view.
#[inline]
pub fn rm_mut(s: &mut [f32], rows: usize, cols: usize) -> MatMut<'_, f32> {
    MatMut::from_row_major_slice_mut(&mut s[..rows * cols], rows, cols)
}

thread_local! {
    /// Set inside [`sequential_products`] on this thread.
    static SEQUENTIAL: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// The products' parallelism: every thread of rayon's pool, or this thread alone inside
/// [`sequential_products`].
pub fn par() -> Par {
    if SEQUENTIAL.get() {
        Par::Seq
    } else {
        Par::rayon(0)
    }
}

/// Runs `f` with the products it starts through [`par`] on this thread alone, for work that is
/// itself one of several run side by side (the training step's two halves of a batch on two
/// cores: each product then needs no fork and join, the tasks of the layers' own parallel loops
/// still go to any thread). The bf16 products' sums do not depend on the split.
pub fn sequential_products<R>(f: impl FnOnce() -> R) -> R {
    struct Restore(bool);
    impl Drop for Restore {
        fn drop(&mut self) {
            SEQUENTIAL.set(self.0);
        }
    }
    let _restore = Restore(SEQUENTIAL.replace(true));
    f()
}

/// `y (n x m) (+)= x (n x k) @ wt (k x m)`, then `epilogue` on each finished block of rows of
/// `y`, with the rows split into blocks that run in parallel, each a sequential product. The
/// epilogue (bias, ReLU) then touches rows while they are in cache, and the threads share no
/// product (measured: convLast1 0.66-0.75x the time of faer's parallel product, the
/// transformer 0.96-0.98x). In bf16, one parallel product and then the epilogue by blocks.
pub fn row_blocks_matmul(
    prec: Precision,
    y: &mut [f32],
    accum: bool,
    x: MatRef<'_, f32>,
    wt: MatRef<'_, f32>,
    epilogue: impl Fn(&mut [f32]) + Sync,
) {
    let (n, m) = (x.nrows(), wt.ncols());
    let acc = if accum { Accum::Add } else { Accum::Replace };
    assert!(y.len() >= n * m);
    let threads = rayon::current_num_threads().max(1);
    let block = n.div_ceil(2 * threads).next_multiple_of(16).max(16);
    if prec == Precision::Bf16 {
        // bf16 packs `wt` for each product it computes: one parallel product packs it once for
        // every block (the blocks' own products packed it four times at batch 1), then the
        // epilogue runs over the same blocks
        bf16::matmul(rm_mut(y, n, m), acc, x, wt, 1.0, par());
        y[..n * m].par_chunks_mut(block * m).for_each(&epilogue);
        return;
    }
    y[..n * m].par_chunks_mut(block * m).enumerate().for_each(|(i, rows)| {
        let r = rows.len() / m;
        matmul(prec, rm_mut(rows, r, m), acc, x.subrows(i * block, r), wt, 1.0, Par::Seq);
        epilogue(rows);
    });
}

/// A raw pointer that parallel tasks use to write disjoint blocks of one buffer.
#[derive(Clone, Copy)]
pub struct SendPtr(pub *mut f32);
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}

impl SendPtr {
    /// The pointer `k` elements on. A method, so closures capture the whole `SendPtr`.
    ///
    /// # Safety
    /// As `pointer::add`.
    pub unsafe fn at(self, k: usize) -> *mut f32 {
        self.0.add(k)
    }
}
