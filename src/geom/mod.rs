//! Geometry shared by the object precompute and the mesh reference renderer:
//! a bounding volume hierarchy over triangles for ray casting.

pub mod bvh;
