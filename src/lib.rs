//! # srtf: shell radiance texture functions
//!
//! Implements the SRTF of Song et al. (The Visual Computer, 2005): from a small
//! voxel *base volume* of a translucent material, precompute how light entering
//! the surface leaves it again (`f_shell`, `f_core`, `f_irra`, and `f_back`
//! beyond the paper), and check every stage against a brute-force reference
//! path tracer.
//!
//! The modules follow the data flow:
//! - [`volume`]: the base volume, its file formats, validation and presets.
//! - [`gpu`]: the wgpu device thread, frame readback and shaders (the only module using wgpu).
//! - [`phase`], [`sampling`], [`hemisphere`]: shared physics and quadrature.
//! - [`sh`]: real spherical harmonics: evaluation, rotation, projection, windows.
//! - [`transport`]: the shell transport precompute (the "material" asset).
//! - [`asset`]: the versioned, checksummed container every asset file uses.
//! - [`compress`]: SVD and SH compression of a material for the GPU, its asset, CPU evaluation.
//! - [`scene`]: the JSON scene document (schema in `api/scene.schema.json`).
//! - [`mod@reference`]: the brute-force volumetric path tracer (ground truth).
//! - [`render`]: the resident GPU renderer and its CPU twin (the compressed formulas per pixel).
//! - [`image_io`]: EXR and PNG output; [`envmap`]: HDR environment maps to SH.
//! - [`service`]: the HTTP service (`srtf serve`): store, job queue, REST API.
//!
//! Conventions (units, frames, the exact meaning of every tabulated function)
//! are those of `PHYSICS.md` in the design folder; where this crate chooses,
//! the choice is written in the module that makes it.

pub mod accuracy;
pub mod asset;
pub mod compress;
pub mod core;
pub mod envmap;
pub mod geom;
pub mod gpu;
pub mod hemisphere;
pub mod image_io;
pub mod mesh;
pub mod object;
pub mod phase;
pub mod plot;
pub mod reference;
pub mod render;
pub mod sampling;
pub mod scene;
pub mod service;
pub mod sh;
pub mod stats;
pub mod transport;
pub mod volume;

/// An RGB triple of linear values (radiance, a coefficient in 1/mm, an albedo).
pub type Rgb = [f32; 3];
