//! `L_c` over light directions as a table: per vertex, its value at the
//! cell centres of an `n x n` octahedral map of the sphere (object frame),
//! read where the SH cannot follow `L_c`.
//!
//! Why a table beside the SH: past the terminator `L_c` falls by orders of
//! magnitude within a few tens of degrees (on a skin1 sphere of radius
//! 10 mm, to 1e-2 of the lit pole's in red and 1e-5 in blue), and the
//! truncated SH of the lit side's large values rings at a few per cent of
//! them, which is the far side's whole signal (`srtf bench exitance`).
//! Point values cannot ring, and the log domain follows an exponential
//! fall exactly. Directional lights read the table; environment light,
//! which integrates `L_c` against a smooth SH, keeps the SH.
//!
//! The map: a direction `d` goes to `p = d.xy / |d|_1`, the lower half
//! folded over the diagonals (`p = (1 - |p.yx|) sign(p.xy)` where `d.z <
//! 0`); cell `(i, j)` spans `[-1 + 2i/n, -1 + 2(i+1)/n]` along x, and its
//! node is its centre. The map's edges fold onto themselves (`(u, -1)` and
//! `(-u, -1)` are one direction), so a neighbour beyond an edge is the
//! mirrored cell on it: `(i, -1) -> (n-1-i, 0)`, `(-1, j) -> (0, n-1-j)`,
//! and likewise at the far edges; the read is continuous everywhere.
//!
//! The read ([`read`]), per channel: the table's bilinear power mean
//! `T = (sum_t w_t v_t^P)^(1/P)`, `P = 1/4`, of the four nodes around the
//! direction, and the SH's value `S`, blended by how far below the
//! vertex's largest node `M` the table is: `alpha S + (1 - alpha) T` with
//! `alpha = smoothstep(SH_FROM, SH_FULL, T / M)`. Where `L_c` is within a
//! few times the SH's truncation error of its peak, the SH is the better
//! interpolant (any mean of four nodes falls short of a peak between
//! them: a plate lit 20 degrees off its normal, -8.8 % in red at 8 x 8
//! nodes against the SH's -2.6 %, `tests/render_end_to_end.rs`; a
//! Catmull-Rom read fixes that and overshoots a plate's horizon by up to
//! 88 %); past the terminator, where `L_c` has fallen below a few per cent
//! of its peak and the SH's ringing is the size of the signal, the table.
//! In the power mean the fall over orders of magnitude becomes a slope
//! (the linear blend carries a lit node's value into a dark node's
//! neighbourhood: 3 to 15 times the table's own values in blue past the
//! terminator of a back-lit skin1 sphere; the log domain takes the
//! geometric mean of a steep fall, 15 % low at 80 degrees from the light
//! there). A node without light is a zero like any other value.

use glam::{DVec2, DVec3};

/// Largest octahedral side.
pub const MAX_SIDE: usize = 16;

/// The power of the table's mean (module doc).
pub const POWER: f64 = 0.25;

/// Below this ratio of the table's value to the vertex's largest node the
/// read is the table's alone (module doc).
pub const SH_FROM: f64 = 0.05;

/// From this ratio on the read is the SH's alone.
pub const SH_FULL: f64 = 0.25;

/// The SH's share of the read at the ratio `r` of the table's value to the
/// vertex's largest node.
pub fn sh_share(r: f64) -> f64 {
    let t = ((r - SH_FROM) / (SH_FULL - SH_FROM)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// An `n x n` octahedral table of directions.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct OctaTable {
    /// Cells per side.
    pub n: usize,
}

/// A unit direction's point in the octahedral square `[-1, 1]^2`.
pub fn encode(d: DVec3) -> DVec2 {
    let s = d.x.abs() + d.y.abs() + d.z.abs();
    if !(s > 0.0) {
        return DVec2::ZERO;
    }
    let p = DVec2::new(d.x / s, d.y / s);
    if d.z >= 0.0 {
        p
    } else {
        let sign = DVec2::new(if p.x >= 0.0 { 1.0 } else { -1.0 }, if p.y >= 0.0 { 1.0 } else { -1.0 });
        (DVec2::ONE - DVec2::new(p.y.abs(), p.x.abs())) * sign
    }
}

/// The unit direction of a point of the octahedral square.
pub fn decode(p: DVec2) -> DVec3 {
    let z = 1.0 - p.x.abs() - p.y.abs();
    let xy = if z >= 0.0 {
        p
    } else {
        let sign = DVec2::new(if p.x >= 0.0 { 1.0 } else { -1.0 }, if p.y >= 0.0 { 1.0 } else { -1.0 });
        (DVec2::ONE - DVec2::new(p.y.abs(), p.x.abs())) * sign
    };
    DVec3::new(xy.x, xy.y, z).normalize()
}

impl OctaTable {
    /// A table of `n x n` nodes.
    pub fn new(n: usize) -> OctaTable {
        OctaTable { n }
    }

    /// Number of nodes, `n^2`.
    pub fn len(&self) -> usize {
        self.n * self.n
    }

    /// Whether the table has no nodes.
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// The node directions, row-major (`j * n + i`).
    pub fn directions(&self) -> Vec<DVec3> {
        (0..self.len()).map(|k| self.direction(k)).collect()
    }

    /// The node index of cell `(i, j)`, with the neighbours beyond an edge
    /// reflected onto it (module doc); `i` and `j` lie in `-1..=n`.
    fn fold(&self, i: i64, j: i64) -> usize {
        let n = self.n as i64;
        let (mut i, mut j) = (i, j);
        if j < 0 {
            (i, j) = (n - 1 - i, -1 - j);
        } else if j >= n {
            (i, j) = (n - 1 - i, 2 * n - 1 - j);
        }
        if i < 0 {
            (i, j) = (-1 - i, n - 1 - j);
        } else if i >= n {
            (i, j) = (2 * n - 1 - i, n - 1 - j);
        }
        (j.clamp(0, n - 1) * n + i.clamp(0, n - 1)) as usize
    }

    /// The four nodes and bilinear weights (the hat functions: positive,
    /// summing to 1) of a direction.
    pub fn taps(&self, d: DVec3) -> [Tap; 4] {
        let p = encode(d.normalize_or(DVec3::Z));
        let n = self.n as f64;
        let t = (p + DVec2::ONE) * 0.5 * n - DVec2::splat(0.5);
        let (i0, j0) = (t.x.floor(), t.y.floor());
        let (fx, fy) = (t.x - i0, t.y - j0);
        let (i0, j0) = (i0 as i64, j0 as i64);
        let w = [[1.0 - fx, fx], [1.0 - fy, fy]];
        std::array::from_fn(|k| {
            let (a, b) = (k % 2, k / 2);
            let node = self.fold(i0 + a as i64, j0 + b as i64);
            Tap { node, weight: w[0][a] * w[1][b], direction: self.direction(node) }
        })
    }

    /// The direction of node `k`.
    pub fn direction(&self, k: usize) -> DVec3 {
        let n = self.n;
        let c = |i: usize| -1.0 + (2 * i + 1) as f64 / n as f64;
        decode(DVec2::new(c(k % n), c(k / n)))
    }
}

/// One node of a bilinear read.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Tap {
    /// The node's index.
    pub node: usize,
    /// Its weight.
    pub weight: f64,
    /// Its direction.
    pub direction: DVec3,
}

/// The table's power mean (module doc) of one vertex's `values`
/// (`[node][c]`) at `taps`.
pub fn blend(values: &[f32], taps: &[Tap]) -> [f64; 3] {
    std::array::from_fn(|c| {
        let m: f64 = taps.iter().map(|t| t.weight * (values[t.node * 3 + c] as f64).max(0.0).powf(POWER)).sum();
        m.max(0.0).powf(1.0 / POWER)
    })
}

/// The read (module doc): the table's `values` of one vertex at `taps`,
/// with the SH's value `sh` at the same direction.
pub fn read(values: &[f32], taps: &[Tap], sh: [f64; 3]) -> [f64; 3] {
    let t = blend(values, taps);
    std::array::from_fn(|c| {
        let m = values.iter().skip(c).step_by(3).fold(0.0f32, |a, &b| a.max(b)) as f64;
        let a = if m > 0.0 { sh_share(t[c] / m) } else { 0.0 };
        a * sh[c].max(0.0) + (1.0 - a) * t[c]
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn encode_and_decode_are_inverse() {
        for k in 0..2000 {
            let a = (k as f64 * 0.618_033_988_75).fract() * std::f64::consts::TAU;
            let z = 1.0 - 2.0 * (k as f64 + 0.5) / 2000.0;
            let r = (1.0 - z * z).sqrt();
            let d = DVec3::new(r * a.cos(), r * a.sin(), z);
            let e = decode(encode(d));
            assert!((e - d).length() < 1e-12, "{d} -> {e}");
        }
    }

    #[test]
    fn taps_sum_to_one_hit_nodes_and_are_continuous_across_the_folds() {
        for n in [2, 5, 8, 12] {
            let t = OctaTable::new(n);
            for (k, d) in t.directions().iter().enumerate() {
                let taps = t.taps(*d);
                let at: f64 = taps.iter().filter(|t| t.node == k).map(|t| t.weight).sum();
                assert!((at - 1.0).abs() < 1e-9, "n {n} node {k}: weight {at}");
            }
            // A smooth function read through the table changes little
            // between two nearby directions anywhere, the folds included.
            let f = |d: DVec3| (2.0 * d.x + d.y * d.y - d.z).exp();
            let values: Vec<f32> = t.directions().iter().flat_map(|d| [f(*d) as f32; 3]).collect();
            let step = 1e-4;
            for k in 0..4000 {
                let a = (k as f64 * 0.618_033_988_75).fract() * std::f64::consts::TAU;
                let z = 1.0 - 2.0 * (k as f64 + 0.5) / 4000.0;
                let r = (1.0 - z * z).sqrt();
                let d = DVec3::new(r * a.cos(), r * a.sin(), z);
                let taps = t.taps(d);
                assert!((taps.iter().map(|x| x.weight).sum::<f64>() - 1.0).abs() < 1e-12);
                let e = (d + DVec3::new(step, -step, step)).normalize();
                let (x, y) = (blend(&values, &taps)[0], blend(&values, &t.taps(e))[0]);
                assert!((x - y).abs() < 0.02 * x.max(y), "n {n} at {d}: {x} against {y}");
            }
        }
    }

    #[test]
    fn the_blend_is_a_power_mean_that_keeps_zeros_and_constants() {
        let t = OctaTable::new(8);
        let taps = t.taps(decode(DVec2::new(0.1, 0.2)));
        assert!(taps.iter().all(|t| t.weight > 0.0), "an interior point reads four nodes");
        let mut values = vec![0.0f32; 64 * 3];
        for tap in &taps {
            values[tap.node * 3..tap.node * 3 + 3].copy_from_slice(&[2.0, 0.0, 1.0]);
        }
        let b = blend(&values, &taps);
        assert!((b[0] - 2.0).abs() < 1e-9 && b[1] == 0.0 && (b[2] - 1.0).abs() < 1e-9, "{b:?}");
        // Two nodes a factor 16 apart, half the weight each: ((1 + 2) / 2)^4.
        let half = |t: Tap, weight: f64| Tap { weight, ..t };
        let pair = [half(taps[0], 0.5), half(taps[1], 0.5)];
        values[taps[0].node * 3] = 1.0;
        values[taps[1].node * 3] = 16.0;
        let got = blend(&values, &pair)[0];
        assert!((got - 1.5f64.powi(4)).abs() < 1e-9, "{got}");
        // The read: the SH where the table is near the vertex's peak, the
        // table far below it, and a smooth blend between.
        let mut v = vec![0.0f32; 64 * 3];
        v[5 * 3] = 1.0;
        for tap in &taps {
            v[tap.node * 3] = 0.5;
        }
        let r = read(&v, &taps, [0.6, 0.0, 0.0])[0];
        assert!((r - 0.6).abs() < 1e-9, "near the peak, the SH: {r}");
        for tap in &taps {
            v[tap.node * 3] = 0.01;
        }
        let r = read(&v, &taps, [-0.3, 0.0, 0.0])[0];
        assert!((r - 0.01).abs() < 1e-9, "far below it, the table: {r}");
        let mid = sh_share(0.15);
        assert!(mid > 0.3 && mid < 0.7 && sh_share(SH_FROM) == 0.0 && sh_share(SH_FULL) == 1.0);
        // At a node, the node's value.
        for (k, d) in t.directions().iter().enumerate() {
            let mut v = vec![0.5f32; 64 * 3];
            v[k * 3] = 7.0;
            assert!((blend(&v, &t.taps(*d))[0] - 7.0).abs() < 1e-6);
        }
    }
}
