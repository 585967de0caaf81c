//! CPU evaluation of the compressed formulas, from the quantised values the
//! GPU reconstructs ([`Packed::values`](super::Packed)): the reference the
//! GPU renderer's tests compare against. Lookups are those of
//! [`Hemisphere::lookup_taps`](crate::hemisphere::Hemisphere::lookup_taps):
//! bilinear in the warped grid (`eval_local`, `eval_env`, `eval_core`), or
//! of a given kind (the `_taps` forms: the renderer's default is
//! piecewise linear), views with [`Edge::Linear`], lights with [`Edge::Zero`].
//! A view below the horizon is looked up at its mirror image (what the
//! lookup does); a light at or below the horizon gives a zero shell term.
//!
//! # Panics
//! A texel index at or beyond the texel count panics (index out of bounds).

use super::Compressed;
use super::local::{self, Dims};
use crate::hemisphere::{Edge, Taps};
use glam::DVec3;

impl Compressed {
    /// Map and weight channel counts.
    fn dims(&self) -> Dims {
        let (mc, wc) = local::channel_counts(self.channels);
        Dims { nl: self.light_n * self.light_n, nv: self.view_n * self.view_n, nt: self.texel_count(), mc, wc }
    }

    /// `f_shell` at view sample `v` and light sample `l` (no interpolation),
    /// 1/sr per unit `E_perp`, RGB.
    pub fn eval_local_sample(&self, texel: usize, v: usize, l: usize) -> [f64; 3] {
        let d = self.dims();
        let g = self.group_of(v);
        let mut out = [0.0; 3];
        for j in 0..self.k {
            for c in 0..3 {
                let sw = j * d.wc + if d.wc == 3 { c } else { 0 };
                let sm = j * d.mc + if d.mc == 3 { c } else { 0 };
                let w = self.weights.value(v * self.k * d.wc + sw, l) as f64;
                let e = self.maps.value(g * self.k * d.mc + sm, texel) as f64;
                out[c] += w * e;
            }
        }
        out
    }

    /// `f_shell(texel, w_v, w_l)` for local lighting, 1/sr per unit
    /// `E_perp`, RGB, directions in the local frame (z along the normal):
    /// bilinear between the sampled views and between the sampled lights,
    /// as the renderer's bilinear variant does (`texel = ty * texels[0] +
    /// tx`; the renderer's default lookups are [`Compressed::eval_local_taps`]'s
    /// with [`Taps::Linear`]).
    pub fn eval_local(&self, texel: usize, view: DVec3, light: DVec3) -> [f64; 3] {
        self.eval_local_taps(texel, view, light, Taps::Bilinear, Taps::Bilinear)
    }

    /// [`Compressed::eval_local`] with lookups of kind `views` between the
    /// sampled views and `lights` between the sampled lights
    /// ([`Hemisphere::lookup_taps`](crate::hemisphere::Hemisphere::lookup_taps)).
    pub fn eval_local_taps(&self, texel: usize, view: DVec3, light: DVec3, views: Taps, lights: Taps) -> [f64; 3] {
        let mut out = [0.0; 3];
        if light.z <= 0.0 {
            return out;
        }
        let vs = self.views().lookup_taps(view, Edge::Linear, views);
        let ls = self.lights().lookup_taps(light, Edge::Zero, lights);
        for &(v, bv) in &vs {
            if bv == 0.0 {
                continue;
            }
            for &(l, al) in &ls {
                if al == 0.0 {
                    continue;
                }
                let f = self.eval_local_sample(texel, v, l);
                for c in 0..3 {
                    out[c] += bv * al * f[c];
                }
            }
        }
        out
    }

    /// The environment-lighting shell term at view sample `v`: `sum_i c_i
    /// L_i` per channel, with `light_sh[c]` the SH light vector of channel
    /// `c` in the local frame (radiance coefficients, [`crate::sh`]'s
    /// convention). Coefficients beyond either vector's length are ignored.
    pub fn eval_env_sample(&self, texel: usize, v: usize, light_sh: &[Vec<f64>; 3]) -> [f64; 3] {
        let nb = crate::sh::count(self.bands);
        std::array::from_fn(|c| {
            let n = nb.min(light_sh[c].len());
            (0..n).map(|i| self.sh.value((v * nb + i) * 3 + c, texel) as f64 * light_sh[c][i]).sum()
        })
    }

    /// The environment-lighting shell term at view direction `view` (local
    /// frame): [`Compressed::eval_env_sample`] interpolated between the
    /// sampled views like [`Compressed::eval_local`].
    pub fn eval_env(&self, texel: usize, view: DVec3, light_sh: &[Vec<f64>; 3]) -> [f64; 3] {
        self.eval_env_taps(texel, view, light_sh, Taps::Bilinear)
    }

    /// [`Compressed::eval_env`] with lookups of kind `views`.
    pub fn eval_env_taps(&self, texel: usize, view: DVec3, light_sh: &[Vec<f64>; 3], views: Taps) -> [f64; 3] {
        let mut out = [0.0; 3];
        for (v, bv) in self.views().lookup_taps(view, Edge::Linear, views) {
            if bv != 0.0 {
                let f = self.eval_env_sample(texel, v, light_sh);
                for c in 0..3 {
                    out[c] += bv * f[c];
                }
            }
        }
        out
    }

    /// `f_core(texel, w_v)`, RGB, interpolated between the sampled views.
    pub fn eval_core(&self, texel: usize, view: DVec3) -> [f64; 3] {
        self.eval_core_taps(texel, view, Taps::Bilinear)
    }

    /// [`Compressed::eval_core`] with lookups of kind `views`.
    pub fn eval_core_taps(&self, texel: usize, view: DVec3, views: Taps) -> [f64; 3] {
        let mut out = [0.0; 3];
        for (v, bv) in self.views().lookup_taps(view, Edge::Linear, views) {
            if bv != 0.0 {
                for c in 0..3 {
                    out[c] += bv * self.core.value(v * 3 + c, texel) as f64;
                }
            }
        }
        out
    }

    /// The whole decompressed `f_shell` in the material's layout
    /// `[light][view][texel][c]` (see [`crate::transport::material`]).
    pub fn decompressed_shell(&self) -> Vec<f32> {
        let d = self.dims();
        let mut out = vec![0.0f32; d.nl * d.nv * d.nt * 3];
        let mut view = vec![0.0f64; d.nl * d.nt * 3];
        for v in 0..d.nv {
            view.iter_mut().for_each(|x| *x = 0.0);
            local::reconstruct_view(
                d,
                self.k,
                0..self.k,
                self.group_of(v),
                v,
                &self.maps.values,
                &self.weights.values,
                &mut view,
            );
            for l in 0..d.nl {
                let dst = ((l * d.nv + v) * d.nt) * 3;
                for i in 0..d.nt * 3 {
                    out[dst + i] = view[l * d.nt * 3 + i] as f32;
                }
            }
        }
        out
    }
}
