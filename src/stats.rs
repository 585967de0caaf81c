//! Error measures and Monte Carlo statistics (PHYSICS.md, "Error measures").

/// Relative RMS error `sqrt(sum (a - b)^2 / sum b^2)` of `a` against the
/// reference `b`, over all entries.
pub fn relative_rms(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len(), "relative_rms: lengths differ");
    let (mut num, mut den) = (0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        num += (x - y) * (x - y);
        den += y * y;
    }
    if den == 0.0 { if num == 0.0 { 0.0 } else { f64::INFINITY } } else { (num / den).sqrt() }
}

/// A comparison of two independent estimates with standard errors, entry by
/// entry: `z_i = (a_i - b_i) / sqrt(se_a_i^2 + se_b_i^2)`.
#[derive(Clone, Copy, Debug)]
pub struct ZStats {
    /// Sum of `z_i^2` (chi-square with `dof` degrees of freedom if both agree).
    pub chi2: f64,
    /// Number of entries with a positive combined standard error.
    pub dof: usize,
    /// Largest `|z_i|`.
    pub max_abs_z: f64,
}

impl ZStats {
    /// Compares `a +- se_a` with `b +- se_b`; entries whose combined standard
    /// error is zero are skipped if they agree exactly and count as infinite
    /// `z` otherwise.
    pub fn compare(a: &[f64], se_a: &[f64], b: &[f64], se_b: &[f64]) -> ZStats {
        let mut s = ZStats { chi2: 0.0, dof: 0, max_abs_z: 0.0 };
        for i in 0..a.len() {
            let se = (se_a[i] * se_a[i] + se_b[i] * se_b[i]).sqrt();
            let d = a[i] - b[i];
            if se == 0.0 {
                if d != 0.0 {
                    s.max_abs_z = f64::INFINITY;
                }
                continue;
            }
            let z = d / se;
            s.chi2 += z * z;
            s.dof += 1;
            s.max_abs_z = s.max_abs_z.max(z.abs());
        }
        s
    }

    /// The chi-square statistic in standard deviations above its mean:
    /// `(chi2 - dof) / sqrt(2 dof)` (normal approximation, good for dof > 50).
    pub fn chi2_sigma(&self) -> f64 {
        if self.dof == 0 { 0.0 } else { (self.chi2 - self.dof as f64) / (2.0 * self.dof as f64).sqrt() }
    }
}

/// The `|z|` that `n` independent standard normal values all stay below with
/// probability `1 - alpha` (Sidak): the two-sided quantile at `alpha / n`.
/// About 4.6 for n = 4096 and alpha = 0.02.
pub fn max_z_bound(n: usize, alpha: f64) -> f64 {
    let p = 1.0 - (1.0 - alpha).powf(1.0 / n.max(1) as f64); // per-test two-sided level
    normal_quantile_upper(p / 2.0)
}

/// `z` with `P(Z > z) = p` for a standard normal, by bisection on erfc.
pub fn normal_quantile_upper(p: f64) -> f64 {
    let (mut lo, mut hi) = (0.0f64, 40.0f64);
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if 0.5 * erfc(mid / std::f64::consts::SQRT_2) > p { lo = mid } else { hi = mid }
    }
    0.5 * (lo + hi)
}

/// Complementary error function (W. J. Cody's rational approximations via
/// the Numerical Recipes `erfcc` form; relative error below 1.2e-7).
pub fn erfc(x: f64) -> f64 {
    let z = x.abs();
    let t = 1.0 / (1.0 + 0.5 * z);
    let r = t
        * (-z * z - 1.265_512_23
            + t * (1.000_023_68
                + t * (0.374_091_96
                    + t * (0.096_784_18
                        + t * (-0.186_288_06
                            + t * (0.278_868_07
                                + t * (-1.135_203_98
                                    + t * (1.488_515_87 + t * (-0.822_152_23 + t * 0.170_872_77)))))))))
            .exp();
    if x >= 0.0 { r } else { 2.0 - r }
}

/// Mean and standard error from independent batch estimates: each batch adds
/// its whole array of estimates, and the standard error of every entry is the
/// spread of its batch values over `sqrt(batches)`.
#[derive(Clone, Debug)]
pub struct BatchStats {
    sum: Vec<f64>,
    sum_sq: Vec<f64>,
    batches: u32,
}

impl BatchStats {
    /// Statistics over `len` entries.
    pub fn new(len: usize) -> BatchStats {
        BatchStats { sum: vec![0.0; len], sum_sq: vec![0.0; len], batches: 0 }
    }

    /// Adds one batch's estimates.
    pub fn add(&mut self, batch: &[f64]) {
        for (i, &x) in batch.iter().enumerate() {
            self.sum[i] += x;
            self.sum_sq[i] += x * x;
        }
        self.batches += 1;
    }

    /// Adds one batch's estimates given as `scale * batch[i]` (f32 tallies).
    pub fn add_scaled(&mut self, batch: &[f32], scale: f64) {
        for (i, &x) in batch.iter().enumerate() {
            let x = x as f64 * scale;
            self.sum[i] += x;
            self.sum_sq[i] += x * x;
        }
        self.batches += 1;
    }

    /// Number of batches added.
    pub fn batches(&self) -> u32 {
        self.batches
    }

    /// The means and standard errors of the means (zero with one batch).
    pub fn finish(&self) -> (Vec<f64>, Vec<f64>) {
        let b = self.batches.max(1) as f64;
        let mean: Vec<f64> = self.sum.iter().map(|s| s / b).collect();
        let se = self
            .sum_sq
            .iter()
            .zip(&mean)
            .map(|(sq, m)| if self.batches < 2 { 0.0 } else { ((sq / b - m * m).max(0.0) / (b - 1.0)).sqrt() })
            .collect();
        (mean, se)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn measures() {
        assert!((relative_rms(&[1.1, 2.0], &[1.0, 2.0]) - (0.01f64 / 5.0).sqrt()).abs() < 1e-12);
        assert!((erfc(0.0) - 1.0).abs() < 1e-7 && (erfc(1.0) - 0.157_299_207).abs() < 1e-7);
        assert!((normal_quantile_upper(0.025) - 1.959_964).abs() < 1e-5);
        let b = max_z_bound(4096, 0.02);
        assert!((4.4..4.8).contains(&b), "{b}");
        let z = ZStats::compare(&[1.0, 2.0], &[0.1, 0.1], &[1.0, 1.0], &[0.0, 0.0]);
        assert_eq!(z.dof, 2);
        assert!((z.max_abs_z - 10.0).abs() < 1e-9 && (z.chi2 - 100.0).abs() < 1e-9);
    }

    #[test]
    fn batch_standard_error() {
        let mut s = BatchStats::new(1);
        for x in [1.0, 2.0, 3.0, 4.0] {
            s.add(&[x]);
        }
        let (m, se) = s.finish();
        // Sample std of 1..4 is sqrt(5/3); over sqrt(4).
        assert!((m[0] - 2.5).abs() < 1e-12 && (se[0] - (5.0f64 / 3.0).sqrt() / 2.0).abs() < 1e-12);
    }
}
