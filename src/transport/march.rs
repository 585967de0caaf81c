//! Exact traversal of the periodic, piecewise-constant base volume.
//!
//! A ray is walked voxel by voxel (Amanatides and Woo) in unwrapped
//! coordinates; voxel indices wrap in x and y. Within a voxel the medium is
//! constant, so optical depth along a segment is exactly `sigma_t * length`.
//! The walk ends where the ray leaves the slab `0 <= z <= H`.

use crate::volume::BaseVolume;
use glam::DVec3;

/// Where a walk ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Exit {
    /// Through the reference plane `z = H`, moving up.
    Top,
    /// Through the bottom plane `z = 0`, moving down.
    Bottom,
    /// The visitor stopped the walk inside the slab.
    Stopped,
}

/// Walks the ray `o + t d` (`o` inside or on the slab, `d` unit, `d.z != 0`
/// unless the ray lies strictly inside the slab) through the volume, calling
/// `visit(voxel_index, t0, t1)` for every voxel segment in order. `visit`
/// returns `false` to stop. Returns how the walk ended and the last `t`.
///
/// A ray with `d.z == 0` never leaves the slab: it is walked until the
/// visitor stops it (callers stop on transmittance or a distance).
#[inline]
pub fn walk(vol: &BaseVolume, o: DVec3, d: DVec3, mut visit: impl FnMut(usize, f64, f64) -> bool) -> (Exit, f64) {
    let h = vol.voxel_size;
    let [nx, ny, nz] = vol.dims;
    let top = nz as f64 * h;
    // Distance to leave the slab.
    let t_exit = if d.z > 0.0 {
        (top - o.z) / d.z
    } else if d.z < 0.0 {
        -o.z / d.z
    } else {
        f64::INFINITY
    };
    let exit = if d.z > 0.0 { Exit::Top } else { Exit::Bottom };
    if t_exit <= 0.0 {
        return (exit, 0.0);
    }
    // Starting cell; a point exactly on a boundary belongs to the cell the ray enters.
    let cell = |x: f64, dx: f64| -> i64 {
        let c = (x / h).floor();
        if dx < 0.0 && (x / h) == c { c as i64 - 1 } else { c as i64 }
    };
    let mut c = [cell(o.x, d.x), cell(o.y, d.y), cell(o.z, d.z)];
    c[2] = c[2].clamp(0, nz as i64 - 1);
    let step = [d.x.signum() as i64, d.y.signum() as i64, d.z.signum() as i64];
    let dirs = [d.x, d.y, d.z];
    let orig = [o.x, o.y, o.z];
    let mut t_next = [0.0f64; 3];
    let mut t_delta = [0.0f64; 3];
    for a in 0..3 {
        if dirs[a] == 0.0 {
            t_next[a] = f64::INFINITY;
            t_delta[a] = f64::INFINITY;
        } else {
            let boundary = if dirs[a] > 0.0 { (c[a] + 1) as f64 * h } else { c[a] as f64 * h };
            t_next[a] = ((boundary - orig[a]) / dirs[a]).max(0.0);
            t_delta[a] = h / dirs[a].abs();
        }
    }
    // Wrapped x, y indices, stepped with the unwrapped cell (no division
    // per voxel: `rem_euclid` once here). The axis of each step is chosen
    // by selects rather than branches: it changes unpredictably from step to
    // step, and a mispredicted branch costs more than the step itself.
    let (nxi, nyi, nzi) = (nx as i64, ny as i64, nz as i64);
    let mut ix = c[0].rem_euclid(nxi);
    let mut iy = c[1].rem_euclid(nyi);
    let mut iz = c[2];
    let [mut tnx, mut tny, mut tnz] = t_next;
    let [tdx, tdy, tdz] = t_delta;
    let mut t = 0.0;
    loop {
        let idx = (iz as usize * ny + iy as usize) * nx + ix as usize;
        // Next boundary along the smallest t_next (x before y before z on ties
        // as `x < y`, `min(x, y) < z` decide).
        let xy = tnx < tny;
        let txy = if xy { tnx } else { tny };
        let az = !(txy < tnz);
        let t1 = (if az { tnz } else { txy }).min(t_exit);
        if !visit(idx, t, t1) {
            return (Exit::Stopped, t1);
        }
        if t1 >= t_exit {
            return (exit, t_exit);
        }
        t = t1;
        let (ax, ay) = (!az & xy, !az & !xy);
        ix += if ax { step[0] } else { 0 };
        iy += if ay { step[1] } else { 0 };
        iz += if az { step[2] } else { 0 };
        tnx = if ax { tnx + tdx } else { tnx };
        tny = if ay { tny + tdy } else { tny };
        tnz = if az { tnz + tdz } else { tnz };
        ix = if ix == nxi { 0 } else { ix };
        ix = if ix < 0 { nxi - 1 } else { ix };
        iy = if iy == nyi { 0 } else { iy };
        iy = if iy < 0 { nyi - 1 } else { iy };
        if iz < 0 || iz >= nzi {
            return (exit, t_exit);
        }
    }
}

/// Transmittance per channel along `o + t d` from `t = 0` to where the ray
/// leaves the slab (upwards or downwards), with the exit point.
/// Walks stop early once every channel's optical depth exceeds 50
/// (transmittance below 2e-22, far below any tabulated value's precision).
#[inline]
pub fn transmittance_to_exit(vol: &BaseVolume, o: DVec3, d: DVec3) -> ([f64; 3], f64) {
    let mut tau = [0.0f64; 3];
    let (_, t) = walk(vol, o, d, |idx, t0, t1| {
        let s = vol.sigma_t[idx];
        let len = t1 - t0;
        for c in 0..3 {
            tau[c] += s[c] as f64 * len;
        }
        tau[0].min(tau[1]).min(tau[2]) < 50.0
    });
    ([(-tau[0]).exp(), (-tau[1]).exp(), (-tau[2]).exp()], t)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::volume::Voxel;

    fn layered() -> BaseVolume {
        // 3 x 2 x 4 voxels of 0.5 mm; sigma_t = k + 1 in layer k.
        let mut v = BaseVolume::filled([3, 2, 4], 0.5, Voxel::EMPTY);
        for k in 0..4 {
            for j in 0..2 {
                for i in 0..3 {
                    v.set(i, j, k, Voxel { sigma_t: [(k + 1) as f32, 0.0, 2.0], albedo: [0.5; 3], g: 0.0 });
                }
            }
        }
        v
    }

    #[test]
    fn optical_depth_is_exact_for_oblique_rays() {
        let v = layered();
        // From the top, going down at mu = 0.6, wrapping many times in x, y.
        let d = DVec3::new(0.64, 0.48, -0.6);
        let (tr, t) = transmittance_to_exit(&v, DVec3::new(1.3, 0.2, 2.0), d);
        // Optical depth: sum over layers of sigma * 0.5 / mu.
        let tau0 = (1.0 + 2.0 + 3.0 + 4.0) * 0.5 / 0.6;
        assert!((tr[0] - (-tau0 as f64).exp()).abs() < 1e-12, "{tr:?}");
        assert!((tr[1] - 1.0).abs() < 1e-15);
        assert!((tr[2] - (-2.0 * 2.0 / 0.6f64).exp()).abs() < 1e-12);
        assert!((t - 2.0 / 0.6).abs() < 1e-12);
        // Segment lengths sum to the path length and visit voxels in order.
        let mut total = 0.0;
        let mut last = 0.0;
        walk(
            &v,
            DVec3::new(0.0, 0.0, 0.7),
            DVec3::new(0.6, -0.8, 0.0).normalize().with_z(0.1).normalize(),
            |_, t0, t1| {
                assert!((t0 - last).abs() < 1e-12 && t1 >= t0);
                last = t1;
                total += t1 - t0;
                true
            },
        );
        assert!(total > 0.0 && (total - last).abs() < 1e-12);
    }

    #[test]
    fn start_on_boundaries_going_either_way() {
        let v = layered();
        // Exactly on the top plane going down, on a voxel corner.
        let (tr, _) = transmittance_to_exit(&v, DVec3::new(0.5, 0.5, 2.0), -DVec3::Z);
        assert!((tr[0] - (-5.0f64).exp()).abs() < 1e-12);
        // Exactly on the bottom plane going up.
        let (tr, _) = transmittance_to_exit(&v, DVec3::new(1.0, 0.0, 0.0), DVec3::Z);
        assert!((tr[0] - (-5.0f64).exp()).abs() < 1e-12);
        // On an interior z boundary going up: only the layers above count.
        let (tr, _) = transmittance_to_exit(&v, DVec3::new(0.25, 0.25, 1.0), DVec3::Z);
        assert!((tr[0] - (-(3.0f64 + 4.0) * 0.5).exp()).abs() < 1e-12, "{tr:?}");
        let (tr, _) = transmittance_to_exit(&v, DVec3::new(0.25, 0.25, 1.0), -DVec3::Z);
        assert!((tr[0] - (-(1.0f64 + 2.0) * 0.5).exp()).abs() < 1e-12, "{tr:?}");
    }
}
