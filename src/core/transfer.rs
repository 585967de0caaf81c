//! Radiance transfer for environment lighting (bi-scale transfer, paper
//! Sec. 4.2; Sloan et al. 2003): per vertex, the matrix `M_T` that maps the
//! object-frame SH coefficients of an environment to the local-frame SH
//! coefficients of the radiance that reaches the vertex, visibility included.
//!
//! `M_T[i][j] = integral_H y_i(d) y_j(R d) V(x, R d) dd`, over the upper
//! hemisphere `H` of the vertex's local frame (`R` maps local to object
//! frame). Light from below the local horizon never reaches the shell
//! (`f_shell` is zero there), so the lower hemisphere is left out; for a
//! closed mesh the surface blocks it anyway.
//!
//! Quadrature: `order` Gauss-Legendre nodes in `cos theta` on `(0, 1)` times
//! `2 order` uniform azimuths. With `order >= bands` it integrates every
//! product of two SH of `bands` bands over the hemisphere exactly, so an
//! unoccluded vertex gets the exact matrix; the visibility's edges are what
//! the remaining nodes sample. Shadow rays use the BVH.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use glam::Vec3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::radiance::{CoreError, ray_epsilon, vertex_point, visible};
use crate::geom::bvh::Bvh;
use crate::mesh::Mesh;
use crate::sh;

/// Settings of the transfer precompute.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TransferSettings {
    /// SH bands (4: 16 x 16 matrices, the paper's).
    pub bands: usize,
    /// Quadrature order: `order x 2 order` directions per vertex.
    pub order: usize,
}

impl Default for TransferSettings {
    fn default() -> Self {
        TransferSettings { bands: 4, order: 8 }
    }
}

impl TransferSettings {
    /// Checks every field.
    pub fn validate(&self) -> Result<(), CoreError> {
        if self.bands == 0 || self.bands > sh::MAX_BANDS {
            return Err(CoreError::Settings(format!("transfer bands must be within 1..={}", sh::MAX_BANDS)));
        }
        if self.order < self.bands || self.order > 64 {
            return Err(CoreError::Settings("transfer order must be within bands..=64".into()));
        }
        Ok(())
    }
}

/// The local-frame hemisphere quadrature: `(direction, weight in sr)`.
pub fn hemisphere_quadrature(order: usize) -> Vec<(Vec3, f64)> {
    let nphi = 2 * order;
    let mut out = Vec::with_capacity(order * nphi);
    for (x, w) in sh::gauss_legendre(order) {
        // Map [-1, 1] to z in (0, 1).
        let z = 0.5 * (x + 1.0);
        let r = (1.0 - z * z).max(0.0).sqrt();
        for k in 0..nphi {
            let phi = 2.0 * std::f64::consts::PI * (k as f64 + 0.5) / nphi as f64;
            out.push((
                Vec3::new((r * phi.cos()) as f32, (r * phi.sin()) as f32, z as f32),
                0.5 * w * 2.0 * std::f64::consts::PI / nphi as f64,
            ));
        }
    }
    out
}

/// Transfer matrices for every vertex.
#[derive(Clone, Debug)]
pub struct Transfer {
    /// SH bands.
    pub bands: usize,
    /// `matrices[(vertex * n + i) * n + j]` with `n = bands^2`: row `i` local,
    /// column `j` object frame.
    pub matrices: Vec<f32>,
    /// Shadow rays cast.
    pub rays: u64,
}

impl Transfer {
    /// The matrix of vertex `v`.
    pub fn matrix(&self, v: usize) -> &[f32] {
        let n = self.bands * self.bands;
        &self.matrices[v * n * n..(v + 1) * n * n]
    }

    /// Local-frame coefficients `M_T L` of vertex `v` for object-frame `light`.
    pub fn apply(&self, v: usize, light: &[f64]) -> Vec<f64> {
        let n = self.bands * self.bands;
        let m = self.matrix(v);
        (0..n).map(|i| (0..n).map(|j| m[i * n + j] as f64 * light[j]).sum()).collect()
    }
}

/// Computes `M_T` for every vertex (module doc). The tile is irrelevant
/// here (transfer is purely geometric), so the local frame is the vertex's.
pub fn compute(
    mesh: &Mesh,
    bvh: &Bvh,
    settings: &TransferSettings,
    progress: &(dyn Fn(f64) + Sync),
    cancel: &AtomicBool,
) -> Result<Transfer, CoreError> {
    settings.validate()?;
    let bands = settings.bands;
    let n = bands * bands;
    let quad = hemisphere_quadrature(settings.order);
    // Local-frame basis values are the same at every vertex.
    let y_local: Vec<Vec<f64>> = quad.iter().map(|(d, _)| sh::eval_vec(bands, d.as_dvec3()).unwrap()).collect();
    let eps = ray_epsilon(mesh);
    let nv = mesh.positions.len();
    let done = AtomicUsize::new(0);
    let mut matrices = vec![0f32; nv * n * n];
    let per = 64;
    matrices.par_chunks_mut(n * n * per).enumerate().try_for_each(|(chunk, out)| {
        if cancel.load(Ordering::Relaxed) {
            return Err(CoreError::Cancelled);
        }
        let mut acc = vec![0.0f64; n * n];
        let mut yw = vec![0.0; n];
        for (i, o) in out.chunks_exact_mut(n * n).enumerate() {
            let v = chunk * per + i;
            let x = vertex_point(mesh, v, [1.0, 1.0], [1, 1]);
            acc.iter_mut().for_each(|a| *a = 0.0);
            for (q, (d, w)) in quad.iter().enumerate() {
                let world = x.to_world(*d);
                if !visible(bvh, &x, world, eps) {
                    continue;
                }
                sh::eval(bands, world.as_dvec3(), &mut yw).map_err(|e| CoreError::Mesh(e.to_string()))?;
                let yl = &y_local[q];
                for a in 0..n {
                    let s = w * yl[a];
                    let row = &mut acc[a * n..(a + 1) * n];
                    for b in 0..n {
                        row[b] += s * yw[b];
                    }
                }
            }
            for (o, a) in o.iter_mut().zip(&acc) {
                *o = *a as f32;
            }
        }
        let k = done.fetch_add(out.len() / (n * n), Ordering::Relaxed) + out.len() / (n * n);
        progress(k as f64 / nv as f64);
        Ok(())
    })?;
    Ok(Transfer { bands, matrices, rays: (nv * quad.len()) as u64 })
}

/// Irradiance on the vertex's normal from local-frame radiance coefficients:
/// the clamped cosine's SH projection (zonal, PHYSICS.md) dotted with them.
pub fn irradiance(bands: usize, local: &[f64]) -> f64 {
    let a = sh::clamped_cosine_factors(bands);
    // Zonal coefficient of max(cos, 0) for band l is A_l / sqrt(4 pi / (2l + 1)) ... expressed
    // through the convolution: E = sum_l A_l L_l0 Y_l0(z), Y_l0(z) = sqrt((2l+1)/(4 pi)).
    (0..bands).map(|l| a[l] * local[l * (l + 1)] * ((2 * l + 1) as f64 / (4.0 * std::f64::consts::PI)).sqrt()).sum()
}
