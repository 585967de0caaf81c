//! Core radiance: light that crosses the shell's bottom plane, diffuses
//! through the homogeneous core and comes back up (paper Sec. 3.3).
//!
//! - [`dipole`]: the dipole diffusion profile `R_d(r)` (Jensen et al. 2001)
//!   with its exact total and tail integrals.
//! - [`slab`]: core radiance for the layered slab (the periodic base volume
//!   tiled over an infinite plane), exact for the dipole model, with the
//!   shell-core interreflection series; it is what the slab reference is
//!   compared with.
//! - [`radiance`]: `L_c` per vertex of a mesh in SH, with the hierarchical
//!   evaluation of the `R_d` convolution.
//! - [`table`]: `L_c` per vertex at the nodes of an octahedral map of light
//!   directions, for directional lights (no SH ringing past the terminator).
//! - [`walk`]: the far field of `L_c` by random walks in the core's own
//!   domain, the mesh inset by the shell depth (the default kernel).
//! - [`transfer`]: per-vertex transfer matrices `M_T` for environment light.

pub mod dipole;
pub mod radiance;
pub mod slab;
pub mod table;
pub mod transfer;
pub mod walk;
