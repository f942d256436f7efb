//! A small deterministic generator (splitmix64), so simulated data is identical everywhere.

/// splitmix64.
#[derive(Clone, Debug)]
pub struct Rng(u64);

impl Rng {
    /// A generator for a seed and any number of stream keys (session, frame, ...).
    pub fn new(seed: u64, keys: &[u64]) -> Rng {
        let mut r = Rng(seed ^ 0x5851_f42d_4c95_7f2d);
        for &k in keys {
            r.0 = r.0.wrapping_add(k.wrapping_mul(0x9E37_79B9_7F4A_7C15));
            r.next_u64();
        }
        r
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Moves a uniform draw of `k` distinct elements of `v` to `v[..k]`, in draw order (a
    /// partial Fisher-Yates shuffle: for each `i < k`, swaps `v[i]` with a random `v[i..]`).
    pub fn draw_prefix<T>(&mut self, v: &mut [T], k: usize) {
        assert!(k <= v.len(), "a draw of {k} from {} elements", v.len());
        for i in 0..k {
            let j = i + (self.next_u64() % (v.len() - i) as u64) as usize;
            v.swap(i, j);
        }
    }

    /// Uniform in [0, 1).
    pub fn f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.f64()
    }

    /// Standard normal (Box-Muller).
    pub fn normal(&mut self) -> f64 {
        let u = self.f64().max(1e-300);
        let v = self.f64();
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    }
}
