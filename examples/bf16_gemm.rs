//! bf16 against f32 products on the model's shapes and layouts (row-major buffers, some operands
//! transposed views): `cargo run --release --example bf16_gemm`.
use faer::{linalg::matmul::matmul, Accum, MatMut, MatRef, Par};
use overlapd::model::kernels::bf16;
use std::time::Instant;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    // (m, n, k, a transposed, b transposed)
    let shapes = [
        (7200, 1024, 256, false, true),
        (7200, 256, 1024, false, true),
        (256, 1024, 7200, true, false),
        (7200, 768, 256, false, true),
        (7200, 256, 1024, false, false),
        (900, 900, 64, false, true),
        (900, 64, 900, true, false),
        (900, 64, 900, false, false),
    ];
    for &(m, n, k, ta, tb) in &shapes {
        let av: Vec<f32> = (0..m * k).map(|i| ((i * 7) % 11) as f32 * 0.1 - 0.5).collect();
        let bv: Vec<f32> = (0..k * n).map(|i| ((i * 5) % 13) as f32 * 0.1 - 0.6).collect();
        let a = if ta {
            MatRef::from_row_major_slice(&av, k, m).transpose()
        } else {
            MatRef::from_row_major_slice(&av, m, k)
        };
        let b = if tb {
            MatRef::from_row_major_slice(&bv, n, k).transpose()
        } else {
            MatRef::from_row_major_slice(&bv, k, n)
        };
        let mut cv = vec![0f32; m * n];
        let flop = 2.0 * (m * n * k) as f64;
        for par in [Par::Seq, Par::rayon(2)] {
            let mut time = |f: &mut dyn FnMut(MatMut<'_, f32>)| {
                median(
                    (0..7)
                        .map(|_| {
                            let c = MatMut::from_row_major_slice_mut(&mut cv, m, n);
                            let t = Instant::now();
                            f(c);
                            t.elapsed().as_secs_f64()
                        })
                        .collect(),
                )
            };
            let f = time(&mut |c| matmul(c, Accum::Replace, a, b, 1.0, par));
            let h = time(&mut |c| bf16::matmul(c, Accum::Replace, a, b, 1.0, par));
            println!("{m}x{n}x{k} ta={ta} tb={tb} {:?}: f32 {:.2} ms {:.0} GFLOP/s, bf16 {:.2} ms {:.0} GFLOP/s, ratio {:.2}", par, f * 1e3, flop / f / 1e9, h * 1e3, flop / h / 1e9, h / f);
        }
    }
}
