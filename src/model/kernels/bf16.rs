//! The bf16 matrix product: `dst (+)= alpha * a @ b` with bf16 operands and f32 accumulation,
//! as PyTorch's bf16 autocast computes its products. Operands are f32 views of any strides; they
//! are rounded to bf16 (nearest, ties to even) while they are packed.
//!
//! On AVX512-BF16 the sums are `vdpbf16ps`'s (16 lanes, each the sum of two bf16 products added
//! to an f32, the odd one first, rounded after each). Every other CPU runs the same arithmetic
//! in f32 ([`Backend`]): a product of two bf16 is exact in f32, so a fused multiply-add of it is
//! `vdpbf16ps`'s step, and the pair's two are added in its order; the same bits, denormals aside
//! (`vdpbf16ps` flushes them to zero, the emulation keeps them). So a map's bf16 descriptors do
//! not depend on which CPU computed them; only the speed does.
//!
//! The layout is BLIS's: `b` is packed once into panels of [`NR`] columns in which each lane holds
//! the pair of rows `2p, 2p + 1` of one column (`vdpbf16ps`'s pairs), blocks of `a` of [`MC`] rows
//! and [`KC`] row pairs are packed per task into micro-panels of [`MR`] rows, and an `MR x NR`
//! micro-kernel keeps its tile of `dst` in 16 registers over a block's pairs (the AVX2 one in
//! four passes of `4 x 16`). Tasks are blocks of `MC` rows of `dst` (tiles of `MC` rows by [`NC`]
//! columns when there are too few blocks for the threads) that share the packed `b`, run on rayon
//! with `Par::Rayon`; [`PackedB`] keeps a packed `b` for several products.

use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;

/// Rows of the micro-kernel's tile.
pub const MR: usize = 8;
/// Columns of the micro-kernel's tile (two registers of 16 lanes).
pub const NR: usize = 32;
/// Row pairs of `a`'s and `b`'s blocks (512 values of the inner dimension: a 32 KiB panel of `b`).
pub const KC: usize = 256;
/// Rows of a task's block of `a`.
pub const MC: usize = 96;
/// Columns of a task's tile of `dst`.
pub const NC: usize = 256;

/// How this CPU runs the products: every backend computes the same sums ([the module](self)).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Backend {
    /// `vdpbf16ps` (AVX512-BF16; AVX512F, BW and DQ for the packing).
    Native,
    /// The sums in f32 fused multiply-adds on AVX2 and FMA.
    Avx2,
    /// The same in portable code (`f32::mul_add`), for any other CPU.
    Portable,
}

impl Backend {
    /// The fastest this CPU runs (found once).
    pub fn detect() -> Backend {
        static FASTEST: std::sync::OnceLock<Backend> = std::sync::OnceLock::new();
        *FASTEST.get_or_init(|| {
            #[cfg(target_arch = "x86_64")]
            {
                if native().is_ok() {
                    return Backend::Native;
                }
                if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                    return Backend::Avx2;
                }
            }
            Backend::Portable
        })
    }

    /// Whether this CPU runs this backend: [`Backend::detect`]'s and every slower one (a CPU
    /// with AVX512F has AVX2 and FMA).
    pub fn runs(self) -> bool {
        self.rank() >= Backend::detect().rank()
    }

    fn rank(self) -> u8 {
        match self {
            Backend::Native => 0,
            Backend::Avx2 => 1,
            Backend::Portable => 2,
        }
    }

    /// Every backend this CPU runs, the fastest first.
    pub fn available() -> Vec<Backend> {
        [Backend::Native, Backend::Avx2, Backend::Portable].into_iter().filter(|b| b.runs()).collect()
    }

    pub fn name(self) -> &'static str {
        match self {
            Backend::Native => "avx512-bf16",
            Backend::Avx2 => "avx2 (emulated)",
            Backend::Portable => "portable (emulated)",
        }
    }
}

/// Whether this CPU has the bf16 instructions (`Ok`), or what it lacks: elsewhere the products are
/// emulated in f32 arithmetic, the same sums, slower than f32's products.
pub fn native() -> Result<(), String> {
    #[cfg(target_arch = "x86_64")]
    {
        let mut missing = Vec::new();
        if !std::arch::is_x86_feature_detected!("avx512f") {
            missing.push("avx512f");
        }
        if !std::arch::is_x86_feature_detected!("avx512bw") {
            missing.push("avx512bw");
        }
        if !std::arch::is_x86_feature_detected!("avx512dq") {
            missing.push("avx512dq");
        }
        if !std::arch::is_x86_feature_detected!("avx512bf16") {
            missing.push("avx512_bf16");
        }
        if missing.is_empty() {
            Ok(())
        } else {
            Err(format!(
                "this CPU lacks {} (native bf16 products need AVX512F, BW, DQ and AVX512-BF16; AMX tiles are not used)",
                missing.join(", ")
            ))
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        Err("native bf16 products need an x86-64 CPU with AVX512-BF16".into())
    }
}

/// `x` rounded to bf16, nearest with ties to even (NaN stays a quiet NaN), as the bits of a bf16.
#[inline(always)]
pub fn to_bf16_bits(x: f32) -> u16 {
    let b = x.to_bits();
    if (b & 0x7fff_ffff) > 0x7f80_0000 {
        return ((b >> 16) | 0x0040) as u16;
    }
    ((b + 0x7fff + ((b >> 16) & 1)) >> 16) as u16
}

/// `x` rounded to bf16 and back (what the products see of an operand).
#[inline(always)]
pub fn round_bf16(x: f32) -> f32 {
    f32::from_bits((to_bf16_bits(x) as u32) << 16)
}

/// `lo` and `hi` rounded to bf16 as one packed pair, the low half `lo` (the even row or column):
/// the lanes `vdpbf16ps` multiplies.
#[inline(always)]
fn pair(lo: f32, hi: f32) -> u32 {
    to_bf16_bits(lo) as u32 | (to_bf16_bits(hi) as u32) << 16
}

/// A pointer that tasks use for disjoint tiles of `dst`.
#[derive(Clone, Copy)]
struct Dst {
    ptr: *mut f32,
    rs: isize,
    cs: isize,
}
unsafe impl Send for Dst {}
unsafe impl Sync for Dst {}

/// `dst (+)= alpha * a @ b` in bf16 products with f32 sums: `Accum::Replace` overwrites `dst`,
/// `Accum::Add` adds to it, as faer's `matmul`. `par` as faer's (`Par::Seq`: this thread only).
/// On this CPU's fastest [`Backend`].
///
/// # Panics
/// When the shapes do not agree.
pub fn matmul(dst: MatMut<'_, f32>, accum: Accum, a: MatRef<'_, f32>, b: MatRef<'_, f32>, alpha: f32, par: Par) {
    matmul_on(Backend::detect(), dst, accum, a, b, alpha, par)
}

/// [`matmul`] on `backend` (the backends' sums are the same: tests compare them).
///
/// # Panics
/// When the shapes do not agree, or when this CPU cannot run `backend` ([`Backend::available`]).
pub fn matmul_on(
    backend: Backend,
    dst: MatMut<'_, f32>,
    accum: Accum,
    a: MatRef<'_, f32>,
    b: MatRef<'_, f32>,
    alpha: f32,
    par: Par,
) {
    let (m, n, k) = (dst.nrows(), dst.ncols(), a.ncols());
    assert!(
        a.nrows() == m && b.nrows() == k && b.ncols() == n,
        "bf16 matmul: {m}x{n} = {}x{} @ {}x{}",
        a.nrows(),
        k,
        b.nrows(),
        b.ncols()
    );
    assert!(backend.runs(), "bf16 matmul: this CPU cannot run the {} products", backend.name());
    if m == 0 || n == 0 {
        return;
    }
    // Packing `a` as a transposed view (its columns contiguous) gathers down its columns, eight
    // rows at a time; packing a row-major `b` interleaves two whole rows, which is faster. When
    // such an `a` is the larger of the two (more rows than `b` has columns: the attention's
    // `P^T dO`, the weight gradients `dY^T X` of a layer with more outputs than inputs), the
    // product is computed as `dst^T = b^T a^T`, which packs the larger one as the row-major `b`.
    // Each value of dst is the same sum of the same bf16 pairs in the same order either way.
    if m > n && a.row_stride() == 1 && a.col_stride() != 1 && b.col_stride() == 1 && b.row_stride() != 1 {
        return matmul_on(backend, dst.transpose_mut(), accum, b.transpose(), a.transpose(), alpha, par);
    }
    let d = Dst { ptr: dst.as_ptr_mut(), rs: dst.row_stride(), cs: dst.col_stride() };
    if k == 0 {
        if matches!(accum, Accum::Replace) {
            for i in 0..m {
                for j in 0..n {
                    // SAFETY: (i, j) is inside dst's m x n view.
                    unsafe { *d.ptr.offset(i as isize * d.rs + j as isize * d.cs) = 0.0 };
                }
            }
        }
        return;
    }
    let kp = k.div_ceil(2);
    let threads = threads_of(par);
    // b packed once: panel j, then row pair p, then NR columns of two bf16 each
    with_buffer(&PACKED_B, n.div_ceil(NR) * kp * NR, |bp| {
        pack_b(backend, b, kp, threads, bp);
        products(backend, d, accum, a, bp, (m, n, kp), alpha, threads);
    });
}

fn threads_of(par: Par) -> usize {
    match par {
        Par::Seq => 1,
        #[allow(unreachable_patterns)]
        _ => par.degree().max(1),
    }
}

/// Packs all of `b` into `bp` (`panels * kp * NR` values).
fn pack_b(be: Backend, b: MatRef<'_, f32>, kp: usize, threads: usize, bp: &mut [u32]) {
    let pack_panel = |(jp, out): (usize, &mut [u32])| pack_b_panel(be, b, jp * NR, kp, out);
    if threads > 1 && (b.nrows() * b.ncols()) >= 1 << 16 {
        bp.par_chunks_mut(kp * NR).enumerate().for_each(pack_panel);
    } else {
        bp.chunks_mut(kp * NR).enumerate().for_each(pack_panel);
    }
}

/// A right-hand operand packed (and rounded to bf16) once, for products that share it: a
/// transformer head's `k^T` and `v` against every block of its queries.
pub struct PackedB {
    data: Vec<u32>,
    k: usize,
    n: usize,
    backend: Backend,
}

impl PackedB {
    /// Packs `b` on this thread, for this CPU's fastest [`Backend`].
    pub fn new(b: MatRef<'_, f32>) -> PackedB {
        let backend = Backend::detect();
        let (k, n) = (b.nrows(), b.ncols());
        let kp = k.div_ceil(2);
        let mut data = vec![0u32; n.div_ceil(NR) * kp * NR];
        if k > 0 {
            pack_b(backend, b, kp, 1, &mut data);
        }
        PackedB { data, k, n, backend }
    }

    /// `dst (+)= alpha * a @ self`, as [`matmul`] with this `b`.
    pub fn matmul(&self, dst: MatMut<'_, f32>, accum: Accum, a: MatRef<'_, f32>, alpha: f32, par: Par) {
        let (m, n, k) = (dst.nrows(), dst.ncols(), a.ncols());
        assert!(
            a.nrows() == m && self.k == k && self.n == n,
            "bf16 matmul: {m}x{n} = {}x{k} @ {}x{}",
            a.nrows(),
            self.k,
            self.n
        );
        if m == 0 || n == 0 || k == 0 {
            // the empty and k = 0 cases as matmul has them
            return matmul_on(self.backend, dst, accum, a, MatRef::from_row_major_slice(&[], k, n), alpha, par);
        }
        let d = Dst { ptr: dst.as_ptr_mut(), rs: dst.row_stride(), cs: dst.col_stride() };
        products(self.backend, d, accum, a, &self.data, (m, n, k.div_ceil(2)), alpha, threads_of(par));
    }
}

thread_local! {
    static PACKED_B: std::cell::RefCell<Vec<u32>> = const { std::cell::RefCell::new(Vec::new()) };
    static PACKED_A: std::cell::RefCell<Vec<u32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Runs `f` on this thread's buffer of at least `len` values (contents unspecified), or on a
/// new one when the buffer is in use further up this thread's stack (rayon runs other tasks on
/// a thread that waits).
fn with_buffer<R>(
    key: &'static std::thread::LocalKey<std::cell::RefCell<Vec<u32>>>,
    len: usize,
    f: impl FnOnce(&mut [u32]) -> R,
) -> R {
    let mut f = Some(f);
    let r = key.with(|cell| match cell.try_borrow_mut() {
        Ok(mut buf) => {
            if buf.len() < len {
                buf.resize(len, 0);
            }
            Some((f.take().unwrap())(&mut buf[..len]))
        }
        Err(_) => None,
    });
    match r {
        Some(r) => r,
        None => (f.take().unwrap())(&mut vec![0u32; len]),
    }
}

/// The products over the packed `b` (`bp`): tasks of `MC` rows (and, when there are too few
/// for the threads, `NC` columns), each packing its own blocks of `a`.
#[allow(clippy::too_many_arguments)]
fn products(
    be: Backend,
    d: Dst,
    accum: Accum,
    a: MatRef<'_, f32>,
    bp: &[u32],
    (m, n, kp): (usize, usize, usize),
    alpha: f32,
    threads: usize,
) {
    let row_blocks = m.div_ceil(MC);
    // tasks: blocks of rows over every column when there are enough to share, else tiles
    let col_blocks = if threads > 1 && row_blocks < 2 * threads { n.div_ceil(NC) } else { 1 };
    let nc_task = if col_blocks == 1 { n } else { NC };
    let task = |t: usize| {
        let (ib, jb) = (t / col_blocks, t % col_blocks);
        let (i0, j0) = (ib * MC, jb * nc_task);
        let (mc, nc) = ((m - i0).min(MC), (n - j0).min(nc_task));
        with_buffer(&PACKED_A, mc.div_ceil(MR) * MR * KC.min(kp), |ap| {
            block_products(be, d, accum, a, bp, ap, (i0, j0, mc, nc, kp), alpha)
        });
    };
    let tasks = row_blocks * col_blocks;
    if threads > 1 && tasks > 1 {
        (0..tasks).into_par_iter().for_each(task);
    } else {
        (0..tasks).for_each(task);
    }
}

/// One task: rows `i0 .. i0 + mc` by columns `j0 .. j0 + nc` of `dst`, over every row pair.
#[allow(clippy::too_many_arguments)]
fn block_products(
    be: Backend,
    d: Dst,
    accum: Accum,
    a: MatRef<'_, f32>,
    bp: &[u32],
    ap: &mut [u32],
    (i0, j0, mc, nc, kp): (usize, usize, usize, usize, usize),
    alpha: f32,
) {
    let mut pc = 0;
    while pc < kp {
        let kc = (kp - pc).min(KC);
        let (ars, aps) = pack_a_block(be, a, i0, mc, pc, kc, ap);
        let first = pc == 0;
        let replace = first && matches!(accum, Accum::Replace);
        for jr in (0..nc).step_by(NR) {
            let jp = (j0 + jr) / NR;
            let bpanel = &bp[(jp * kp + pc) * NR..(jp * kp + pc + kc) * NR];
            let cols = (nc - jr).min(NR);
            for ir in (0..mc).step_by(MR) {
                let apanel = &ap[(ir / MR) * MR * kc..(ir / MR + 1) * MR * kc];
                let rows = (mc - ir).min(MR);
                if rows == MR && cols == NR && d.cs == 1 {
                    // SAFETY: matmul_on checked that this CPU runs `be`; the panels hold kc
                    // pairs of MR rows and NR columns, (ars, aps) address pair (r, p) inside the
                    // A panel, and the full tile at (i0 + ir, j0 + jr) is inside dst, written by
                    // this task alone.
                    unsafe {
                        let out = d.ptr.offset((i0 + ir) as isize * d.rs + (j0 + jr) as isize);
                        let out = Out { ptr: out, rs: d.rs, alpha, replace };
                        kernel(be, kc, apanel.as_ptr(), ars, aps, bpanel.as_ptr(), out)
                    };
                } else {
                    let mut tile = [[0f32; NR]; MR];
                    // SAFETY: as above, into a tile of MR x NR with unit column stride.
                    unsafe {
                        let out =
                            Out { ptr: tile.as_mut_ptr() as *mut f32, rs: NR as isize, alpha: 1.0, replace: true };
                        kernel(be, kc, apanel.as_ptr(), ars, aps, bpanel.as_ptr(), out)
                    };
                    // SAFETY: the tile's rows and columns are inside dst, and no other task writes them.
                    unsafe { merge(be, d, i0 + ir, j0 + jr, rows, cols, &tile, alpha, replace) };
                }
            }
        }
        pc += kc;
    }
}

/// Packs columns `j0 .. j0 + NR` of `b` (zero past its end): for each row pair `p`, `NR` lanes
/// `(b[2p, j], b[2p + 1, j])`, the low half the even row.
fn pack_b_panel(be: Backend, b: MatRef<'_, f32>, j0: usize, kp: usize, out: &mut [u32]) {
    let (k, n) = (b.nrows(), b.ncols());
    let cols = (n - j0).min(NR);
    let (ptr, rs, cs) = (b.as_ptr(), b.row_stride(), b.col_stride());
    if cs == 1 && cols == NR {
        for p in 0..kp {
            let (i0, i1) = (2 * p, 2 * p + 1);
            // SAFETY: NR values from (i, j0) on are inside row i < k of b's view; out holds
            // kp * NR values; both callers (matmul_on, PackedB::new) run a backend this CPU has.
            unsafe {
                let r0 = ptr.offset(i0 as isize * rs + j0 as isize);
                let r1 = if i1 < k { Some(ptr.offset(i1 as isize * rs + j0 as isize)) } else { None };
                simd::interleave_rows(be, r0, r1, out.as_mut_ptr().add(p * NR));
            }
        }
        return;
    }
    if rs == 1 {
        // columns of b contiguous: each column's pairs in a row, then spread over the panel
        let mut pairs = vec![0u32; kp];
        for j in 0..cols {
            // SAFETY: k values down column j0 + j < n are inside b's view.
            let col = unsafe { std::slice::from_raw_parts(ptr.offset((j0 + j) as isize * cs), k) };
            simd::pairs(be, col, &mut pairs);
            for (p, &v) in pairs.iter().enumerate() {
                out[p * NR + j] = v;
            }
        }
        for p in 0..kp {
            out[p * NR + cols..(p + 1) * NR].fill(0);
        }
        return;
    }
    // SAFETY (every read below): row < k and column < n, inside b's view.
    let at = |i: usize, j: usize| unsafe { *ptr.offset(i as isize * rs + j as isize * cs) };
    for p in 0..kp {
        let row = &mut out[p * NR..(p + 1) * NR];
        let (i0, i1) = (2 * p, 2 * p + 1);
        for (j, v) in row.iter_mut().enumerate().take(cols) {
            *v = pair(at(i0, j0 + j), if i1 < k { at(i1, j0 + j) } else { 0.0 });
        }
        row[cols..].fill(0);
    }
}

/// Packs rows `i0 .. i0 + mc` and row pairs `pc .. pc + kc` of `a` into micro-panels of `MR`
/// rows (zero past `a`'s end) of pairs `(a[i, 2p], a[i, 2p + 1])`, and returns where pair
/// `(r, p)` of a panel is, `r * ars + p * aps`: row by row when `a`'s rows are contiguous
/// (`(kc, 1)`), else pair by pair (`(1, MR)`).
fn pack_a_block(
    be: Backend,
    a: MatRef<'_, f32>,
    i0: usize,
    mc: usize,
    pc: usize,
    kc: usize,
    out: &mut [u32],
) -> (usize, usize) {
    let (m, k) = (a.nrows(), a.ncols());
    let (ptr, rs, cs) = (a.as_ptr(), a.row_stride(), a.col_stride());
    let (k0, k1) = (2 * pc, (2 * (pc + kc)).min(k));
    // the bf16 pair (a[i, c], a[i, c + 1]), zero past column k1, read one value at a time
    let pair_at = |i: usize, c: usize| {
        // SAFETY: row i < m and columns below k1 <= k are inside a's view.
        let at = |c: usize| if c < k1 { unsafe { *ptr.offset(i as isize * rs + c as isize * cs) } } else { 0.0 };
        pair(at(c), at(c + 1))
    };
    let rows_of = |r: usize| (0..MR).map(move |ii| i0 + r * MR + ii).map(move |i| (i < m && i < i0 + mc).then_some(i));
    if cs == 1 {
        for (r, panel) in out.chunks_mut(MR * kc).take(mc.div_ceil(MR)).enumerate() {
            for (ii, i) in rows_of(r).enumerate() {
                let dst = &mut panel[ii * kc..(ii + 1) * kc];
                match i {
                    Some(i) => {
                        // SAFETY: values k0 .. k1 of row i are inside a's view.
                        let row =
                            unsafe { std::slice::from_raw_parts(ptr.offset(i as isize * rs + k0 as isize), k1 - k0) };
                        simd::pairs(be, row, dst);
                    }
                    None => dst.fill(0),
                }
            }
        }
        return (kc, 1);
    }
    for (r, panel) in out.chunks_mut(MR * kc).take(mc.div_ceil(MR)).enumerate() {
        let first = i0 + r * MR;
        if rs == 1 && first + MR <= m.min(i0 + mc) {
            // a's columns contiguous (a transposed view): MR rows of two pairs at a time
            let mut p = 0;
            while p + 2 <= kc && k0 + 2 * p + 4 <= k1 {
                // SAFETY: columns k0 + 2p .. + 4 < k of rows first .. first + MR are inside a's
                // view; the panel holds kc * MR values; matmul_on checked the backend.
                unsafe {
                    let col = |c: usize| ptr.offset(first as isize + (k0 + 2 * p + c) as isize * cs);
                    simd::interleave_cols8(be, [col(0), col(1), col(2), col(3)], panel.as_mut_ptr().add(p * MR));
                }
                p += 2;
            }
            for p in p..kc {
                for ii in 0..MR {
                    let i = first + ii;
                    panel[p * MR + ii] = pair_at(i, k0 + 2 * p);
                }
            }
            continue;
        }
        for (ii, i) in rows_of(r).enumerate() {
            let Some(i) = i else {
                for p in 0..kc {
                    panel[p * MR + ii] = 0;
                }
                continue;
            };
            for p in 0..kc {
                panel[p * MR + ii] = pair_at(i, k0 + 2 * p);
            }
        }
    }
    (1, MR)
}

/// Where a micro-kernel writes its tile: `MR` rows of `NR` contiguous values `rs` apart, as
/// `out = (replace ? 0 : out) + alpha * tile`.
#[derive(Clone, Copy)]
struct Out {
    ptr: *mut f32,
    rs: isize,
    alpha: f32,
    replace: bool,
}

/// The `MR x NR` micro-kernel on backend `be`: `a_panel @ b_panel` over `kc` row pairs, pair
/// `(r, p)` of the A panel at `a[r * ars + p * aps]`, merged into `out`.
///
/// # Safety
/// This CPU runs `be`; `a` holds every pair `(r, p)` for `r < MR`, `p < kc`, `b` points at
/// `kc * NR` values, and `out` at `MR` rows of `NR` values no one else touches.
unsafe fn kernel(be: Backend, kc: usize, a: *const u32, ars: usize, aps: usize, b: *const u32, out: Out) {
    match be {
        #[cfg(target_arch = "x86_64")]
        Backend::Native => kernel_native(kc, a, ars, aps, b, out),
        #[cfg(target_arch = "x86_64")]
        Backend::Avx2 => kernel_avx2(kc, a, ars, aps, b, out),
        _ => kernel_portable(kc, a, ars, aps, b, out),
    }
}

/// The odd (high) and even (low) bf16 of a packed pair, as f32.
#[inline(always)]
fn unpair(v: u32) -> (f32, f32) {
    (f32::from_bits(v & 0xffff_0000), f32::from_bits(v << 16))
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn kernel_native(kc: usize, a: *const u32, ars: usize, aps: usize, b: *const u32, out: Out) {
    use std::arch::x86_64::*;
    let mut c = [[_mm512_setzero_ps(); 2]; MR];
    let rows: [*const u32; MR] = std::array::from_fn(|r| a.add(r * ars));
    for p in 0..kc {
        let b0 = _mm512_loadu_si512(b.add(p * NR) as *const _);
        let b1 = _mm512_loadu_si512(b.add(p * NR + 16) as *const _);
        let (b0, b1) = (std::mem::transmute::<__m512i, __m512bh>(b0), std::mem::transmute::<__m512i, __m512bh>(b1));
        let off = p * aps;
        for (cr, row) in c.iter_mut().zip(&rows) {
            let av = std::mem::transmute::<__m512i, __m512bh>(_mm512_set1_epi32(*row.add(off) as i32));
            cr[0] = _mm512_dpbf16_ps(cr[0], av, b0);
            cr[1] = _mm512_dpbf16_ps(cr[1], av, b1);
        }
    }
    let al = _mm512_set1_ps(out.alpha);
    for (r, cr) in c.iter().enumerate() {
        let row = out.ptr.offset(r as isize * out.rs);
        for (h, &v) in cr.iter().enumerate() {
            let o = if out.replace {
                _mm512_mul_ps(al, v)
            } else {
                _mm512_fmadd_ps(al, v, _mm512_loadu_ps(row.add(16 * h)))
            };
            _mm512_storeu_ps(row.add(16 * h), o);
        }
    }
}

/// `vdpbf16ps`'s sums on AVX2: per lane and pair, `c = fma(a_odd, b_odd, c)` then
/// `c = fma(a_even, b_even, c)` (each product exact in f32: `vdpbf16ps`'s two roundings). Sixteen
/// registers hold a `4 x 16` quarter of the tile, so the tile takes four passes over the pairs.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn kernel_avx2(kc: usize, a: *const u32, ars: usize, aps: usize, b: *const u32, out: Out) {
    use std::arch::x86_64::*;
    let high = _mm256_set1_epi32(0xffff_0000u32 as i32);
    let al = _mm256_set1_ps(out.alpha);
    for r0 in [0, 4] {
        let rows: [*const u32; 4] = std::array::from_fn(|r| a.add((r0 + r) * ars));
        for j0 in [0, 16] {
            let mut c = [[_mm256_setzero_ps(); 2]; 4];
            for p in 0..kc {
                let w0 = _mm256_loadu_si256(b.add(p * NR + j0) as *const __m256i);
                let w1 = _mm256_loadu_si256(b.add(p * NR + j0 + 8) as *const __m256i);
                let odd =
                    [_mm256_castsi256_ps(_mm256_and_si256(w0, high)), _mm256_castsi256_ps(_mm256_and_si256(w1, high))];
                let even = [
                    _mm256_castsi256_ps(_mm256_slli_epi32::<16>(w0)),
                    _mm256_castsi256_ps(_mm256_slli_epi32::<16>(w1)),
                ];
                let off = p * aps;
                for (cr, row) in c.iter_mut().zip(&rows) {
                    let (ao, ae) = unpair(*row.add(off));
                    let (ao, ae) = (_mm256_set1_ps(ao), _mm256_set1_ps(ae));
                    cr[0] = _mm256_fmadd_ps(ao, odd[0], cr[0]);
                    cr[1] = _mm256_fmadd_ps(ao, odd[1], cr[1]);
                    cr[0] = _mm256_fmadd_ps(ae, even[0], cr[0]);
                    cr[1] = _mm256_fmadd_ps(ae, even[1], cr[1]);
                }
            }
            for (r, cr) in c.iter().enumerate() {
                let row = out.ptr.offset((r0 + r) as isize * out.rs).add(j0);
                for (h, &v) in cr.iter().enumerate() {
                    let o = if out.replace {
                        _mm256_mul_ps(al, v)
                    } else {
                        _mm256_fmadd_ps(al, v, _mm256_loadu_ps(row.add(8 * h)))
                    };
                    _mm256_storeu_ps(row.add(8 * h), o);
                }
            }
        }
    }
}

/// The same sums as [`kernel_avx2`], in portable code.
unsafe fn kernel_portable(kc: usize, a: *const u32, ars: usize, aps: usize, b: *const u32, out: Out) {
    let mut c = [[0f32; NR]; MR];
    for p in 0..kc {
        let bp: [(f32, f32); NR] = std::array::from_fn(|j| unpair(*b.add(p * NR + j)));
        for (r, cr) in c.iter_mut().enumerate() {
            let (ao, ae) = unpair(*a.add(r * ars + p * aps));
            for (v, &(bo, be)) in cr.iter_mut().zip(&bp) {
                *v = ae.mul_add(be, ao.mul_add(bo, *v));
            }
        }
    }
    for (r, cr) in c.iter().enumerate() {
        let row = std::slice::from_raw_parts_mut(out.ptr.offset(r as isize * out.rs), NR);
        for (o, &v) in row.iter_mut().zip(cr) {
            *o = if out.replace { out.alpha * v } else { out.alpha.mul_add(v, *o) };
        }
    }
}

/// The conversions the packing does in bulk: AVX-512 on the native backend, scalar code (the
/// same roundings) on the others.
mod simd {
    use super::{pair, Backend};

    /// `out[p] = (x[2p], x[2p + 1])` as bf16 pairs (the low half the even value), zero past
    /// `x`'s end. Callers run a backend this CPU has.
    pub fn pairs(be: Backend, x: &[f32], out: &mut [u32]) {
        #[cfg(target_arch = "x86_64")]
        if be == Backend::Native {
            // SAFETY: the CPU has the native backend's instructions (the callers' contract).
            unsafe { pairs_avx512(x, out) };
            return;
        }
        let _ = be;
        pairs_scalar(x, out)
    }

    fn pairs_scalar(x: &[f32], out: &mut [u32]) {
        for (p, o) in out.iter_mut().enumerate() {
            *o = pair(x.get(2 * p).copied().unwrap_or(0.0), x.get(2 * p + 1).copied().unwrap_or(0.0));
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
    unsafe fn pairs_avx512(x: &[f32], out: &mut [u32]) {
        use std::arch::x86_64::*;
        let full = (x.len() / 32).min(out.len() / 16);
        for c in 0..full {
            let lo = _mm512_loadu_ps(x.as_ptr().add(32 * c));
            let hi = _mm512_loadu_ps(x.as_ptr().add(32 * c + 16));
            // cvtne2ps_pbh(a, b): b's values in the low half, a's in the high
            let v = _mm512_cvtne2ps_pbh(hi, lo);
            _mm512_storeu_si512(out.as_mut_ptr().add(16 * c) as *mut _, std::mem::transmute::<__m512bh, __m512i>(v));
        }
        pairs_scalar(&x[(32 * full).min(x.len())..], &mut out[16 * full..]);
    }

    /// Lane `j` of `out[0 .. 32]` = `(r0[j], r1[j])` (zero for a missing `r1`).
    ///
    /// # Safety
    /// `r0` (and `r1`) point at 32 values, `out` at 32; the CPU runs `be`.
    pub unsafe fn interleave_rows(be: Backend, r0: *const f32, r1: Option<*const f32>, out: *mut u32) {
        #[cfg(target_arch = "x86_64")]
        if be == Backend::Native {
            return interleave_rows_avx512(r0, r1, out);
        }
        let _ = be;
        for j in 0..32 {
            *out.add(j) = pair(*r0.add(j), r1.map_or(0.0, |r1| *r1.add(j)));
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
    unsafe fn interleave_rows_avx512(r0: *const f32, r1: Option<*const f32>, out: *mut u32) {
        use std::arch::x86_64::*;
        // words 0, 16, 1, 17, ...: even row's value, then the odd row's, per column
        let idx = _mm512_set_epi16(
            31, 15, 30, 14, 29, 13, 28, 12, 27, 11, 26, 10, 25, 9, 24, 8, 23, 7, 22, 6, 21, 5, 20, 4, 19, 3, 18, 2, 17,
            1, 16, 0,
        );
        for h in 0..2 {
            let a = _mm512_loadu_ps(r0.add(16 * h));
            let b = match r1 {
                Some(r1) => _mm512_loadu_ps(r1.add(16 * h)),
                None => _mm512_setzero_ps(),
            };
            let v = std::mem::transmute::<__m512bh, __m512i>(_mm512_cvtne2ps_pbh(b, a));
            _mm512_storeu_si512(out.add(16 * h) as *mut _, _mm512_permutexvar_epi16(idx, v));
        }
    }

    /// `out[0 .. 8]` = `(c[0][r], c[1][r])` for `r < 8`, `out[8 .. 16]` = `(c[2][r], c[3][r])`:
    /// two row pairs of eight rows of a matrix stored by columns.
    ///
    /// # Safety
    /// Each `c[i]` points at 8 values, `out` at 16; the CPU runs `be`.
    pub unsafe fn interleave_cols8(be: Backend, c: [*const f32; 4], out: *mut u32) {
        #[cfg(target_arch = "x86_64")]
        if be == Backend::Native {
            return interleave_cols8_avx512(c, out);
        }
        let _ = be;
        for h in 0..2 {
            for r in 0..8 {
                *out.add(8 * h + r) = pair(*c[2 * h].add(r), *c[2 * h + 1].add(r));
            }
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512dq,avx512bw,avx512bf16")]
    unsafe fn interleave_cols8_avx512(c: [*const f32; 4], out: *mut u32) {
        use std::arch::x86_64::*;
        let idx = _mm512_set_epi16(
            31, 15, 30, 14, 29, 13, 28, 12, 27, 11, 26, 10, 25, 9, 24, 8, 23, 7, 22, 6, 21, 5, 20, 4, 19, 3, 18, 2, 17,
            1, 16, 0,
        );
        // words 0-7 column 0, 8-15 column 2, 16-23 column 1, 24-31 column 3
        let lo = _mm512_insertf32x8::<1>(_mm512_castps256_ps512(_mm256_loadu_ps(c[0])), _mm256_loadu_ps(c[2]));
        let hi = _mm512_insertf32x8::<1>(_mm512_castps256_ps512(_mm256_loadu_ps(c[1])), _mm256_loadu_ps(c[3]));
        let v = std::mem::transmute::<__m512bh, __m512i>(_mm512_cvtne2ps_pbh(hi, lo));
        _mm512_storeu_si512(out as *mut _, _mm512_permutexvar_epi16(idx, v));
    }
}

/// `dst[i0 + r, j0 + c] = (replace ? 0 : dst) + alpha * tile[r][c]` for the tile's `rows x cols`,
/// fused, as the micro-kernels' own merge (`vfmadd`): a value has the same bits whether its tile
/// was whole or cut at dst's edge, and whichever way `matmul` oriented the product.
///
/// # Safety
/// The block is inside `dst`'s view and no other thread touches it; this CPU runs `be`.
#[allow(clippy::too_many_arguments)]
unsafe fn merge(
    be: Backend,
    d: Dst,
    i0: usize,
    j0: usize,
    rows: usize,
    cols: usize,
    tile: &[[f32; NR]; MR],
    alpha: f32,
    replace: bool,
) {
    #[cfg(target_arch = "x86_64")]
    if be != Backend::Portable {
        // both have FMA (every CPU with AVX512F does), so `mul_add` is one instruction
        return merge_fma(d, i0, j0, rows, cols, tile, alpha, replace);
    }
    let _ = be;
    merge_any(d, i0, j0, rows, cols, tile, alpha, replace)
}

#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "fma")]
unsafe fn merge_fma(
    d: Dst,
    i0: usize,
    j0: usize,
    rows: usize,
    cols: usize,
    tile: &[[f32; NR]; MR],
    alpha: f32,
    replace: bool,
) {
    merge_any(d, i0, j0, rows, cols, tile, alpha, replace)
}

#[allow(clippy::too_many_arguments)]
#[inline(always)]
unsafe fn merge_any(
    d: Dst,
    i0: usize,
    j0: usize,
    rows: usize,
    cols: usize,
    tile: &[[f32; NR]; MR],
    alpha: f32,
    replace: bool,
) {
    let put = |o: &mut f32, v: f32| *o = if replace { alpha * v } else { alpha.mul_add(v, *o) };
    let at = |r: usize, c: usize| d.ptr.offset((i0 + r) as isize * d.rs + (j0 + c) as isize * d.cs);
    if d.cs == 1 {
        for (r, t) in tile.iter().enumerate().take(rows) {
            let out = std::slice::from_raw_parts_mut(at(r, 0), cols);
            out.iter_mut().zip(t).for_each(|(o, &v)| put(o, v));
        }
    } else if d.rs == 1 {
        // the columns contiguous: a transposed dst (`matmul`'s `dst^T = b^T a^T`)
        for c in 0..cols {
            let out = std::slice::from_raw_parts_mut(at(0, c), rows);
            out.iter_mut().zip(tile).for_each(|(o, t)| put(o, t[c]));
        }
    } else {
        for (r, t) in tile.iter().enumerate().take(rows) {
            for (c, &v) in t.iter().enumerate().take(cols) {
                put(&mut *at(r, c), v);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use faer::Mat;

    fn lcg(seed: u64) -> impl FnMut() -> f32 {
        let mut s = seed;
        move || {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        }
    }

    /// f64 sums of the bf16-rounded operands: what the product must equal up to f32 summation.
    fn reference(a: MatRef<'_, f32>, b: MatRef<'_, f32>) -> Vec<f64> {
        let (m, n, k) = (a.nrows(), b.ncols(), a.ncols());
        let mut out = vec![0f64; m * n];
        for i in 0..m {
            for j in 0..n {
                let mut s = 0f64;
                for p in 0..k {
                    s += round_bf16(a[(i, p)]) as f64 * round_bf16(b[(p, j)]) as f64;
                }
                out[i * n + j] = s;
            }
        }
        out
    }

    #[test]
    fn rounding_is_nearest_even() {
        assert_eq!(to_bf16_bits(1.0), 0x3f80);
        // 1 + 2^-8 is half way between 1 and 1 + 2^-7: ties to the even 1.0
        assert_eq!(to_bf16_bits(f32::from_bits(0x3f80_8000)), 0x3f80);
        // 1 + 3 * 2^-8 is half way between 1 + 2^-7 and 1 + 2^-6: ties to even 1 + 2^-6
        assert_eq!(to_bf16_bits(f32::from_bits(0x3f81_8000)), 0x3f82);
        assert_eq!(to_bf16_bits(f32::from_bits(0x3f80_8001)), 0x3f81);
        assert!(round_bf16(f32::NAN).is_nan());
        assert_eq!(round_bf16(f32::INFINITY), f32::INFINITY);
        assert_eq!(round_bf16(-0.0).to_bits(), (-0.0f32).to_bits());
        for x in [0.1f32, -3.7, 1e-20, 6.5e4, 123.456] {
            assert_eq!(to_bf16_bits(x), half::bf16::from_f32(x).to_bits(), "{x}");
        }
    }

    /// How a test operand is laid out in memory.
    #[derive(Clone, Copy, Debug)]
    enum Layout {
        RowMajor,
        ColMajor,
        /// neither stride 1 (every second value of every third row, say)
        Strided,
    }

    /// A `rows x cols` matrix of `f(i, j)` laid out as `layout`: its backing values and strides.
    fn laid_out(rows: usize, cols: usize, layout: Layout, f: impl Fn(usize, usize) -> f32) -> (Vec<f32>, isize, isize) {
        let (rs, cs, len) = match layout {
            Layout::RowMajor => (cols, 1, rows * cols),
            Layout::ColMajor => (1, rows, rows * cols),
            Layout::Strided => (2 * cols + 3, 2, rows * (2 * cols + 3)),
        };
        let mut v = vec![f32::NAN; len.max(1)];
        for i in 0..rows {
            for j in 0..cols {
                v[i * rs + j * cs] = f(i, j);
            }
        }
        (v, rs as isize, cs as isize)
    }

    #[test]
    fn products_match_an_f64_reference_on_odd_shapes_and_layouts() {
        let mut rnd = lcg(3);
        let layouts = [Layout::RowMajor, Layout::ColMajor, Layout::Strided];
        for &(m, n, k) in &[
            (1, 1, 1),
            (7, 33, 5),
            (9, 31, 513),
            (97, 257, 64),
            (130, 40, 1031),
            (8, 32, 2),
            (200, 300, 3),
            (16, 64, 36),
        ] {
            let av: Vec<f32> = (0..m * k).map(|_| rnd()).collect();
            let bv: Vec<f32> = (0..k * n).map(|_| rnd()).collect();
            let want = {
                let a = MatRef::from_row_major_slice(&av, m, k);
                let b = MatRef::from_row_major_slice(&bv, k, n);
                reference(a, b)
            };
            let mut combos = Vec::new();
            for x in layouts {
                for y in layouts {
                    for z in layouts {
                        combos.push((x, y, z));
                    }
                }
            }
            for (la, lb, ld) in combos {
                let (abuf, ars, acs) = laid_out(m, k, la, |i, j| av[i * k + j]);
                let (bbuf, brs, bcs) = laid_out(k, n, lb, |i, j| bv[i * n + j]);
                // SAFETY: the buffers hold every (i, j) at i * rs + j * cs.
                let a = unsafe { MatRef::from_raw_parts(abuf.as_ptr(), m, k, ars, acs) };
                let b = unsafe { MatRef::from_raw_parts(bbuf.as_ptr(), k, n, brs, bcs) };
                for (be, par) in Backend::available().into_iter().flat_map(|be| [(be, Par::Seq), (be, Par::rayon(2))]) {
                    for accum in [Accum::Replace, Accum::Add] {
                        let start = |i: usize, j: usize| (i + 2 * j) as f32 * 0.01;
                        let (mut dbuf, drs, dcs) = laid_out(m, n, ld, start);
                        // SAFETY: as above, and nothing else holds dbuf.
                        let dst = unsafe { MatMut::from_raw_parts_mut(dbuf.as_mut_ptr(), m, n, drs, dcs) };
                        matmul_on(be, dst, accum, a, b, 0.5, par);
                        for i in 0..m {
                            for j in 0..n {
                                let base = if matches!(accum, Accum::Add) { start(i, j) as f64 } else { 0.0 };
                                let w = base + 0.5 * want[i * n + j];
                                let got = dbuf[i * drs as usize + j * dcs as usize] as f64;
                                // f32 sums of k products of magnitude <= 1
                                let tol = 4e-6 * (k as f64).sqrt().max(1.0) + 1e-6 * w.abs();
                                assert!(
                                    (got - w).abs() <= tol,
                                    "{m}x{n}x{k} {be:?} {la:?} {lb:?} -> {ld:?} {par:?} {accum:?} ({i},{j}): {got} vs {w}"
                                );
                            }
                        }
                        // nothing outside the view is written
                        if let Layout::Strided = ld {
                            let inside = dbuf
                                .iter()
                                .enumerate()
                                .filter(|(x, _)| (x % drs as usize).is_multiple_of(2) && (x % drs as usize) / 2 < n)
                                .count();
                            assert!(dbuf.iter().filter(|v| v.is_nan()).count() >= dbuf.len() - inside);
                        }
                    }
                }
            }
        }
    }

    /// Every value is the same sum of the same bf16 pairs in the same order whatever the
    /// operands' and dst's layouts, the threads, whether `matmul` computes `dst^T = b^T a^T` or
    /// cuts a tile at dst's edge, and the backend (`vdpbf16ps` or its emulation: every one this
    /// CPU runs): the same bits, which training's reproducibility and a map's descriptors rest on.
    #[test]
    fn every_layout_and_split_gives_the_same_bits() {
        let mut rnd = lcg(21);
        let layouts = [Layout::RowMajor, Layout::ColMajor, Layout::Strided];
        let backends = Backend::available();
        eprintln!("bf16 backends on this CPU: {backends:?}");
        for &(m, n, k) in &[(130, 40, 1031), (40, 130, 515), (97, 33, 64), (9, 300, 7)] {
            let av: Vec<f32> = (0..m * k).map(|_| rnd()).collect();
            let bv: Vec<f32> = (0..k * n).map(|_| rnd()).collect();
            let start = |i: usize, j: usize| (i as f32 - 2.0 * j as f32) * 0.013;
            let mut first: Option<Vec<u32>> = None;
            for la in layouts {
                for lb in layouts {
                    for ld in layouts {
                        let (abuf, ars, acs) = laid_out(m, k, la, |i, j| av[i * k + j]);
                        let (bbuf, brs, bcs) = laid_out(k, n, lb, |i, j| bv[i * n + j]);
                        // SAFETY: the buffers hold every (i, j) at i * rs + j * cs.
                        let a = unsafe { MatRef::from_raw_parts(abuf.as_ptr(), m, k, ars, acs) };
                        let b = unsafe { MatRef::from_raw_parts(bbuf.as_ptr(), k, n, brs, bcs) };
                        for (be, par) in backends.iter().flat_map(|&be| [(be, Par::Seq), (be, Par::rayon(2))]) {
                            let (mut dbuf, drs, dcs) = laid_out(m, n, ld, start);
                            // SAFETY: as above, and nothing else holds dbuf.
                            let dst = unsafe { MatMut::from_raw_parts_mut(dbuf.as_mut_ptr(), m, n, drs, dcs) };
                            matmul_on(be, dst, Accum::Add, a, b, 0.75, par);
                            let bits: Vec<u32> = (0..m * n)
                                .map(|x| dbuf[(x / n) * drs as usize + (x % n) * dcs as usize].to_bits())
                                .collect();
                            match &first {
                                None => first = Some(bits),
                                Some(f) => assert!(*f == bits, "{m}x{n}x{k} {be:?} {la:?} {lb:?} -> {ld:?} {par:?}"),
                            }
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn a_packed_operand_gives_the_products_of_the_unpacked_one() {
        let mut rnd = lcg(9);
        for &(m, n, k) in &[(128, 900, 64), (37, 64, 901), (5, 3, 1), (4, 7, 0)] {
            let a = Mat::<f32>::from_fn(m, k, |_, _| rnd());
            let bt = Mat::<f32>::from_fn(n, k, |_, _| rnd());
            let packed = PackedB::new(bt.transpose());
            for accum in [Accum::Replace, Accum::Add] {
                let mut x = Mat::<f32>::from_fn(m, n, |i, j| (i * j) as f32);
                let mut y = x.clone();
                matmul(x.as_mut(), accum, a.as_ref(), bt.transpose(), 0.25, Par::Seq);
                packed.matmul(y.as_mut(), accum, a.as_ref(), 0.25, Par::rayon(2));
                assert!(x == y, "{m}x{n}x{k} {accum:?}");
            }
        }
    }

    #[test]
    fn a_transposed_view_and_a_strided_destination() {
        let mut rnd = lcg(5);
        let (m, n, k) = (45, 70, 99);
        let at = Mat::<f32>::from_fn(k, m, |_, _| rnd());
        let b = Mat::<f32>::from_fn(k, n, |_, _| rnd());
        let want = reference(at.transpose(), b.as_ref());
        // a column-major destination seen transposed: row stride 1
        let mut dt = Mat::<f32>::zeros(n, m);
        matmul(dt.as_mut().transpose_mut(), Accum::Replace, at.transpose(), b.as_ref(), 1.0, Par::rayon(2));
        for i in 0..m {
            for j in 0..n {
                assert!((dt[(j, i)] as f64 - want[i * n + j]).abs() < 1e-4, "({i},{j})");
            }
        }
    }
}
