//! The test scene the GPU tests and the golden images share: a small jade
//! material (8 x 8 texels, 8 x 8 directions, 100 photons per light: noise
//! does not matter, every renderer sees the same tables) on the built-in
//! torus over marble.

use std::sync::atomic::AtomicBool;

use srtf::mesh::builtin::torus;
use srtf::object::{ObjectAsset, ObjectSettings};
use srtf::scene::HomogeneousCore;
use srtf::transport::material::Tables;
use srtf::transport::{Precompute, Settings};
use srtf::volume::presets::{PresetSpec, build};

/// The material's tables.
pub fn jade_tables() -> Tables {
    let vol = build(&PresetSpec::Jade { seed: 5, dims: Some([16, 16, 8]), voxel_size_mm: Some(0.1) }).unwrap();
    let s = Settings {
        texels: [8, 8],
        view_n: 8,
        light_n: 8,
        photons: 100,
        light_group: 64,
        batches: 4,
        direct_samples: 1,
        seed: 3,
        max_order: 0,
        // The unbiased estimator: these tolerances are set by its reported errors.
        estimator: srtf::transport::Estimator::Photon,
        gather: Default::default(),
    };
    Precompute::new(&vol, s).unwrap().run(&|_| {}, &AtomicBool::new(false)).unwrap()
}

/// The torus (6 mm and 2.5 mm radii, 64 x 32 segments) made of `tables` over marble.
pub fn jade_torus(tables: &Tables) -> ObjectAsset {
    jade_object(torus_mesh(), tables)
}

/// The mesh of [`jade_torus`].
pub fn torus_mesh() -> srtf::mesh::Mesh {
    torus(6.0, 2.5, 64, 32).unwrap().0
}

/// `mesh` made of `tables` over marble, default object settings.
pub fn jade_object(mesh: srtf::mesh::Mesh, tables: &Tables) -> ObjectAsset {
    let core = HomogeneousCore::measured("marble", 0.0).unwrap();
    ObjectAsset::precompute(mesh, tables, "jade", &core, &ObjectSettings::default(), &|_| {}, &AtomicBool::new(false))
        .unwrap()
}
