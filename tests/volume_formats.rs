//! Base-volume files, Mitsuba grid import and procedural presets: round trips,
//! one bad input per validation rule, and the presets' determinism,
//! periodicity and table formulas.

use serde_json::json;
use srtf::asset::{self, AssetError};
use srtf::volume::format::{self, VolumeFileError};
use srtf::volume::mitsuba::{self, Grid, Import, MitsubaError};
use srtf::volume::presets::{self, PresetError, PresetSpec, TileNoise};
use srtf::volume::{BaseVolume, VolumeError, Voxel};

/// A small volume with distinct values in every voxel, and an empty one.
fn sample_volume() -> BaseVolume {
    let mut v = BaseVolume::filled([5, 4, 3], 0.05, Voxel::EMPTY);
    for k in 0..3 {
        for j in 0..4 {
            for i in 0..5 {
                let n = v.index(i, j, k) as f32;
                let vox = Voxel {
                    sigma_t: [n * 0.1, n * 0.2 + 1.0, 3.0],
                    albedo: [n / 60.0, 0.5, 1.0],
                    g: (n - 30.0) / 31.0,
                };
                v.set(i, j, k, vox);
            }
        }
    }
    v.set(4, 3, 2, Voxel::EMPTY);
    v
}

// ---------------------------------------------------------------- our format

#[test]
fn format_round_trips_bit_exactly_with_provenance_and_id() {
    let v = sample_volume();
    let bytes = format::encode(&v, Some(r#"{"name":"test"}"#));
    let (back, id) = format::decode(&bytes).unwrap();
    assert_eq!(back, v);
    assert_eq!(id, asset::content_id(&bytes));
    assert_eq!(id.len(), 64);
    let f = format::decode_file(&bytes).unwrap();
    assert_eq!(f.provenance.as_deref(), Some(r#"{"name":"test"}"#));
    // Same content, same id; different content, different id.
    assert_eq!(format::decode(&format::encode(&v, Some(r#"{"name":"test"}"#))).unwrap().1, id);
    assert_ne!(format::decode(&format::encode(&v, None)).unwrap().1, id);
    assert_eq!(&bytes[4..8], format::KIND);
    assert_eq!(u32::from_le_bytes(bytes[8..12].try_into().unwrap()), format::VERSION);
}

#[test]
fn format_save_and_load_through_a_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("sub").join("jade.vol");
    let spec = PresetSpec::Jade { seed: 3, dims: Some([16, 8, 6]), voxel_size_mm: None };
    let v = presets::build(&spec).unwrap();
    let prov = serde_json::to_string(&spec).unwrap();
    let id = format::save(&v, Some(&prov), &path).unwrap();
    let (back, id2) = format::load(&path).unwrap();
    assert_eq!((back, id2), (v, id));
    let f = format::decode_file(&std::fs::read(&path).unwrap()).unwrap();
    let spec_back: PresetSpec = serde_json::from_str(f.provenance.as_deref().unwrap()).unwrap();
    assert_eq!(spec_back, spec);
}

fn asset_err(r: Result<(BaseVolume, String), VolumeFileError>) -> AssetError {
    match r {
        Err(VolumeFileError::Asset(e)) => e,
        other => panic!("expected a container error, got {other:?}"),
    }
}

fn volume_err(r: Result<(BaseVolume, String), VolumeFileError>) -> VolumeError {
    match r {
        Err(VolumeFileError::Volume(e)) => e,
        other => panic!("expected a volume error, got {other:?}"),
    }
}

#[test]
fn format_truncated_at_any_length_is_a_truncation_error() {
    let bytes = format::encode(&sample_volume(), Some("p"));
    let hlen = u32::from_le_bytes(bytes[12..16].try_into().unwrap()) as usize;
    for cut in [0, 3, 8, 15, 16, 16 + hlen, 16 + hlen + 8, 16 + hlen + 9, bytes.len() - 32, bytes.len() - 1] {
        let e = asset_err(format::decode(&bytes[..cut]));
        assert!(matches!(e, AssetError::Truncated(_)), "cut at {cut}: {e}");
    }
}

#[test]
fn format_flipped_byte_is_a_checksum_error() {
    let bytes = format::encode(&sample_volume(), None);
    for at in [20, bytes.len() / 2, bytes.len() - 33, bytes.len() - 1] {
        let mut b = bytes.clone();
        b[at] ^= 0x10;
        let e = asset_err(format::decode(&b));
        assert!(matches!(e, AssetError::Checksum), "flip at {at}: {e}");
    }
}

#[test]
fn format_wrong_magic_kind_and_version_are_refused() {
    let bytes = format::encode(&sample_volume(), None);
    let mut b = bytes.clone();
    b[0] = b'X';
    assert!(matches!(asset_err(format::decode(&b)), AssetError::WrongKind { .. }));
    let mat = asset::encode(b"MAT ", 1, &json!({}), &[]);
    assert!(matches!(asset_err(format::decode(&mat)), AssetError::WrongKind { .. }));
    let v2 = asset::encode(format::KIND, 2, &json!({"dims": [1, 1, 1], "voxel_size_mm": 0.1}), &[0u8; 28]);
    let e = asset_err(format::decode(&v2));
    assert!(matches!(e, AssetError::Version { found: 2, supported: 1, .. }), "{e}");
}

#[test]
fn format_header_dims_are_checked_before_allocating() {
    for dims in [json!([1_000_000_000u64, 1, 1]), json!([1000, 1000, 1000]), json!([0, 4, 4])] {
        let b = asset::encode(format::KIND, 1, &json!({"dims": dims, "voxel_size_mm": 0.05}), &[0u8; 28]);
        let e = volume_err(format::decode(&b));
        assert!(matches!(e, VolumeError::Dimensions { .. }), "{dims}: {e}");
    }
    let b = asset::encode(format::KIND, 1, &json!({"dims": [0, 4, 4], "voxel_size_mm": 0.05}), &[]);
    assert!(volume_err(format::decode(&b)).to_string().contains("at least 1"));
}

#[test]
fn format_payload_size_mismatch_says_expected_and_found() {
    let b = asset::encode(format::KIND, 1, &json!({"dims": [2, 2, 2], "voxel_size_mm": 0.05}), &[0u8; 100]);
    match format::decode(&b) {
        Err(e @ VolumeFileError::PayloadSize { expected: 224, found: 100, .. }) => {
            assert!(e.to_string().contains("224") && e.to_string().contains("100"), "{e}");
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn format_bad_header_and_voxel_size_are_refused() {
    let b = asset::encode(format::KIND, 1, &json!({"dims": [1, 1, 1]}), &[0u8; 28]);
    assert!(matches!(asset_err(format::decode(&b)), AssetError::Header(_)));
    let b = asset::encode(format::KIND, 1, &json!({"dims": [1, 1, 1], "voxel_size_mm": 0.1, "x": 1}), &[0u8; 28]);
    assert!(matches!(asset_err(format::decode(&b)), AssetError::Header(_)));
    let b = asset::encode(format::KIND, 1, &json!({"dims": [1, 1, 1], "voxel_size_mm": 0.0}), &[0u8; 28]);
    assert_eq!(volume_err(format::decode(&b)), VolumeError::VoxelSize(0.0));
}

#[test]
fn format_every_voxel_rule_is_enforced_on_decode() {
    type Breaker = fn(&mut BaseVolume);
    let cases: [(&str, &str, Breaker); 5] = [
        ("sigma_t", "finite", |v| v.sigma_t[7][1] = f32::NAN),
        ("sigma_t", ">= 0", |v| v.sigma_t[7][1] = -0.5),
        ("albedo", "[0, 1]", |v| v.albedo[7][1] = 1.01),
        ("g", "|g| must be < 1", |v| v.g[7] = 1.0),
        ("g", "|g| must be < 1", |v| v.g[7] = -1.5),
    ];
    for (field, rule, breaker) in cases {
        let mut v = sample_volume();
        breaker(&mut v);
        let e = volume_err(format::decode(&format::encode(&v, None)));
        // Voxel 7 is (2, 1, 0) in a 5 x 4 x 3 volume.
        match &e {
            VolumeError::Value { i: 2, j: 1, k: 0, field: f, .. } if *f == field => {}
            _ => panic!("{field}: {e}"),
        }
        assert!(e.to_string().contains(rule), "{e}");
        // save refuses to write the same volume.
        let dir = tempfile::tempdir().unwrap();
        assert!(format::save(&v, None, &dir.path().join("x.vol")).is_err());
    }
}

// ------------------------------------------------------------------ Mitsuba

fn grid(res: [usize; 3], channels: usize, h: f32, f: impl Fn(usize, usize, usize, usize) -> f32) -> Grid {
    let mut data = Vec::new();
    for z in 0..res[2] {
        for y in 0..res[1] {
            for x in 0..res[0] {
                for c in 0..channels {
                    data.push(f(x, y, z, c));
                }
            }
        }
    }
    let bbox_min = [-1.0, 2.0, 0.5];
    let bbox_max = [0, 1, 2].map(|a| bbox_min[a] + res[a] as f32 * h);
    Grid { res, channels, bbox_min, bbox_max, data }
}

fn sig(x: usize, y: usize, z: usize, c: usize) -> f32 {
    (x + 10 * y + 100 * z) as f32 * 0.01 + c as f32
}

fn alb(x: usize, y: usize, z: usize, c: usize) -> f32 {
    ((x * 7 + y * 3 + z * 5 + c) % 10) as f32 / 10.0
}

#[test]
fn mitsuba_grids_round_trip_with_one_and_three_channels() {
    for channels in [1, 3] {
        let g = grid([4, 3, 2], channels, 0.25, sig);
        let bytes = mitsuba::write_grid(&g);
        assert_eq!(bytes.len(), 48 + 24 * channels * 4);
        assert_eq!(mitsuba::read_grid(&bytes).unwrap(), g);
    }
}

#[test]
fn mitsuba_import_maps_x_y_z_to_i_j_k_and_broadcasts_one_channel() {
    let st = grid([4, 3, 2], 3, 0.05, sig);
    let al = grid([4, 3, 2], 1, 0.05, |x, y, z, _| alb(x, y, z, 0));
    let st = mitsuba::read_grid(&mitsuba::write_grid(&st)).unwrap();
    let al = mitsuba::read_grid(&mitsuba::write_grid(&al)).unwrap();
    let opts = Import { g: 0.3, density_scale: 2.0, voxel_size_mm: None };
    let v = mitsuba::import(&st, &al, &opts).unwrap();
    assert_eq!(v.dims, [4, 3, 2]);
    assert!((v.voxel_size - 0.05).abs() < 1e-6, "{}", v.voxel_size);
    for (i, j, k) in [(0, 0, 0), (3, 0, 0), (0, 2, 0), (0, 0, 1), (3, 2, 1), (1, 2, 1)] {
        let vox = v.voxel(i, j, k);
        assert_eq!(vox.sigma_t, [0, 1, 2].map(|c| 2.0 * sig(i, j, k, c)), "({i}, {j}, {k})");
        assert_eq!(vox.albedo, [alb(i, j, k, 0); 3]);
        assert_eq!(vox.g, 0.3);
    }
    let d = Import::default();
    assert_eq!((d.g, d.density_scale, d.voxel_size_mm), (0.0, 1.0, None));
}

#[test]
fn mitsuba_bad_headers_name_their_rule() {
    let good = mitsuba::write_grid(&grid([2, 2, 2], 1, 0.1, sig));
    let set_i32 = |at: usize, v: i32| {
        let mut b = good.clone();
        b[at..at + 4].copy_from_slice(&v.to_le_bytes());
        b
    };
    let mut b = good.clone();
    b[1] = b'X';
    let e = mitsuba::read_grid(&b).unwrap_err();
    assert!(matches!(e, MitsubaError::BadMagic(_)) && e.to_string().contains("'VOL'"), "{e}");
    let mut b = good.clone();
    b[3] = 4;
    assert_eq!(mitsuba::read_grid(&b), Err(MitsubaError::Version(4)));
    assert_eq!(mitsuba::read_grid(&set_i32(4, 2)), Err(MitsubaError::Encoding(2)));
    assert_eq!(mitsuba::read_grid(&set_i32(20, 2)), Err(MitsubaError::Channels(2)));
    assert_eq!(mitsuba::read_grid(&set_i32(12, -3)), Err(MitsubaError::Resolution([2, -3, 2])));
    assert_eq!(mitsuba::read_grid(&set_i32(16, 0)), Err(MitsubaError::Resolution([2, 2, 0])));
    // Huge dims are refused from the header alone, before any allocation.
    let e = mitsuba::read_grid(&set_i32(8, i32::MAX)).unwrap_err();
    assert!(matches!(e, MitsubaError::Dims(VolumeError::Dimensions { .. })), "{e}");
    let mut huge = set_i32(8, 1000);
    huge[12..20].copy_from_slice(&[232, 3, 0, 0, 232, 3, 0, 0]);
    assert!(matches!(mitsuba::read_grid(&huge), Err(MitsubaError::Dims(_))));
}

#[test]
fn mitsuba_truncated_data_says_expected_and_found() {
    let good = mitsuba::write_grid(&grid([2, 2, 2], 3, 0.1, sig));
    assert_eq!(good.len(), 48 + 96);
    for cut in [0, 2, 4, 30, 47] {
        let e = mitsuba::read_grid(&good[..cut]).unwrap_err();
        assert_eq!(e, MitsubaError::Truncated { what: "the header", expected: 48, found: cut });
    }
    for cut in [48, 100, 143] {
        let e = mitsuba::read_grid(&good[..cut]).unwrap_err();
        assert!(matches!(e, MitsubaError::Truncated { expected: 144, found, .. } if found == cut), "{e}");
        assert!(e.to_string().contains("144") && e.to_string().contains(&cut.to_string()), "{e}");
    }
    let mut long = good.clone();
    long.extend_from_slice(&[0; 4]);
    assert_eq!(mitsuba::read_grid(&long), Err(MitsubaError::TrailingBytes { expected: 144, found: 148 }));
}

#[test]
fn mitsuba_non_finite_values_are_refused() {
    let mut b = mitsuba::write_grid(&grid([2, 2, 2], 1, 0.1, sig));
    b[48 + 4 * 5..48 + 4 * 6].copy_from_slice(&f32::NAN.to_le_bytes());
    let e = mitsuba::read_grid(&b).unwrap_err();
    assert!(matches!(e, MitsubaError::NonFinite { index: 5, .. }) && e.to_string().contains("finite"), "{e}");
    let mut b = mitsuba::write_grid(&grid([2, 2, 2], 1, 0.1, sig));
    b[36..40].copy_from_slice(&f32::INFINITY.to_le_bytes());
    let e = mitsuba::read_grid(&b).unwrap_err();
    assert!(matches!(e, MitsubaError::NonFinite { what: "bounding box", index: 3, .. }), "{e}");
    // In-memory grids are checked on import too.
    let mut st = grid([2, 2, 2], 1, 0.1, sig);
    st.data[3] = f32::NEG_INFINITY;
    let al = grid([2, 2, 2], 1, 0.1, alb);
    let e = mitsuba::import(&st, &al, &Import::default()).unwrap_err();
    assert!(matches!(e, MitsubaError::NonFinite { what: "sigma_t grid", index: 3, .. }), "{e}");
}

#[test]
fn mitsuba_import_refuses_mismatched_grids_and_bad_values() {
    let st = grid([4, 3, 2], 1, 0.1, sig);
    let al = grid([4, 3, 3], 1, 0.1, alb);
    let e = mitsuba::import(&st, &al, &Import::default()).unwrap_err();
    assert_eq!(e, MitsubaError::ResolutionMismatch { sigma_t: [4, 3, 2], albedo: [4, 3, 3] });
    let al = grid([4, 3, 2], 1, 0.1, |_, _, _, _| 1.5);
    let e = mitsuba::import(&st, &al, &Import::default()).unwrap_err();
    assert!(matches!(e, MitsubaError::Volume(VolumeError::Value { field: "albedo", .. })), "{e}");
    let st_neg = grid([4, 3, 2], 1, 0.1, |_, _, _, _| -1.0);
    let al = grid([4, 3, 2], 1, 0.1, alb);
    let e = mitsuba::import(&st_neg, &al, &Import::default()).unwrap_err();
    assert!(e.to_string().contains(">= 0"), "{e}");
    let e = mitsuba::import(&st, &al, &Import { g: 1.0, ..Import::default() }).unwrap_err();
    assert!(matches!(e, MitsubaError::Option(_)) && e.to_string().contains("|g|"), "{e}");
    let e = mitsuba::import(&st, &al, &Import { density_scale: f32::NAN, ..Import::default() }).unwrap_err();
    assert!(matches!(e, MitsubaError::Option(_)), "{e}");
    let mut two = grid([4, 3, 2], 1, 0.1, sig);
    two.channels = 2;
    assert_eq!(mitsuba::import(&two, &al, &Import::default()), Err(MitsubaError::Channels(2)));
    let mut short = grid([4, 3, 2], 1, 0.1, sig);
    short.data.pop();
    assert!(matches!(mitsuba::import(&short, &al, &Import::default()), Err(MitsubaError::DataLength { .. })));
}

#[test]
fn mitsuba_non_cubic_voxels_need_an_override() {
    let mut st = grid([4, 4, 2], 1, 0.1, sig);
    st.bbox_max[2] = st.bbox_min[2] + 0.4; // z cells 0.2 mm, x and y 0.1 mm
    let al = grid([4, 4, 2], 1, 0.1, alb);
    let e = mitsuba::import(&st, &al, &Import::default()).unwrap_err();
    assert!(matches!(e, MitsubaError::NonCubic { a: 'x', b: 'z', .. }), "{e}");
    let msg = e.to_string();
    assert!(msg.contains("x and z") && msg.contains("voxel_size_mm"), "{msg}");
    let v = mitsuba::import(&st, &al, &Import { voxel_size_mm: Some(0.07), ..Import::default() }).unwrap();
    assert_eq!(v.voxel_size, 0.07);
    // Within 1e-4 relative counts as cubic.
    let mut st2 = grid([4, 4, 2], 1, 0.1, sig);
    st2.bbox_max[1] = st2.bbox_min[1] + 0.4 * (1.0 + 5e-5);
    assert!(mitsuba::import(&st2, &al, &Import::default()).is_ok());
    // An override outside the allowed range is still refused.
    let e = mitsuba::import(&st, &al, &Import { voxel_size_mm: Some(-1.0), ..Import::default() }).unwrap_err();
    assert_eq!(e, MitsubaError::Volume(VolumeError::VoxelSize(-1.0)));
}

// ------------------------------------------------------------------ presets

fn jade(seed: u64) -> BaseVolume {
    presets::build(&PresetSpec::Jade { seed, dims: None, voxel_size_mm: None }).unwrap()
}

fn skin(seed: u64) -> BaseVolume {
    presets::build(&PresetSpec::Skin { seed, dims: None, voxel_size_mm: None }).unwrap()
}

#[test]
fn presets_are_deterministic_and_depend_on_the_seed() {
    assert_eq!(jade(1), jade(1));
    assert_ne!(jade(1), jade(2));
    assert_eq!(skin(5), skin(5));
    assert_ne!(skin(5), skin(6));
    let j = jade(1);
    assert_eq!((j.dims, j.voxel_size), ([64, 64, 16], 0.05));
    assert!((j.thickness() - 0.8).abs() < 1e-12 && (j.tile_size()[0] - 3.2).abs() < 1e-12);
}

#[test]
fn tile_noise_repeats_one_period_away() {
    for (seed, period, octaves) in [(1, [4, 4], 4), (9, [3, 5], 3), (2, [1, 2], 2)] {
        let n = TileNoise::new(seed, period, octaves);
        let (px, py) = (f64::from(period[0]), f64::from(period[1]));
        let mut differs = 0;
        for s in 0..200 {
            let (x, y, z) = (s as f64 * 0.173 - 5.0, s as f64 * 0.311 - 7.0, s as f64 * 0.07);
            let v = n.eval(x, y, z);
            for (dx, dy) in [(px, 0.0), (0.0, py), (-px, 2.0 * py)] {
                assert!((n.eval(x + dx, y + dy, z) - v).abs() < 1e-9, "seed {seed} at ({x}, {y}, {z})");
            }
            // Half a period away is a different value: the test can fail.
            if (n.eval(x + 0.5 * px + 0.25, y, z) - v).abs() > 1e-3 {
                differs += 1;
            }
        }
        assert!(differs > 150, "{differs}");
    }
}

/// Mean |difference| of channel-1 sigma_t between columns `a` and `b` (x index)
/// or, with `along_y`, rows.
fn column_mad(v: &BaseVolume, a: usize, b: usize, along_y: bool) -> f64 {
    let [nx, ny, nz] = v.dims;
    let m = if along_y { nx } else { ny };
    let mut sum = 0.0;
    for k in 0..nz {
        for t in 0..m {
            let (p, q) =
                if along_y { (v.index(t, a, k), v.index(t, b, k)) } else { (v.index(a, t, k), v.index(b, t, k)) };
            sum += f64::from((v.sigma_t[p][1] - v.sigma_t[q][1]).abs());
        }
    }
    sum / (m * nz) as f64
}

#[test]
fn presets_tile_without_seams() {
    // Across the wrap (column nx-1 to column 0) a periodic preset differs like
    // any pair of neighbouring columns: the ratio seam / mean neighbour
    // difference averages about 1 (0.99 over 48 seeds), and is 2.2 when the
    // pattern's period is half a lattice cell off. Columns half a tile apart
    // differ about 3 times more than neighbours.
    let mut ratios = Vec::new();
    let mut far_ratios = Vec::new();
    for (name, v) in [
        ("jade 1", jade(1)),
        ("jade 7", jade(7)),
        ("jade 11", jade(11)),
        ("jade 19", jade(19)),
        ("skin 1", skin(1)),
        ("skin 4", skin(4)),
        ("skin 9", skin(9)),
        ("skin 13", skin(13)),
    ] {
        for along_y in [false, true] {
            let n = v.dims[if along_y { 1 } else { 0 }];
            let neighbours: Vec<f64> = (0..n - 1).map(|a| column_mad(&v, a, a + 1, along_y)).collect();
            let typical = neighbours.iter().sum::<f64>() / neighbours.len() as f64;
            let seam = column_mad(&v, n - 1, 0, along_y);
            assert!(seam <= 2.0 * typical, "{name} along y {along_y}: seam {seam}, typical {typical}");
            ratios.push(seam / typical);
            far_ratios.push(column_mad(&v, 0, n / 2, along_y) / typical);
        }
    }
    let mean = |r: &[f64]| r.iter().sum::<f64>() / r.len() as f64;
    assert!(mean(&ratios) < 1.3, "seam ratios {ratios:?}");
    assert!(mean(&far_ratios) > 2.0, "far ratios {far_ratios:?}");
}

#[test]
fn jade_mesostructure_is_only_in_the_top_layers() {
    for seed in [1, 2, 3] {
        let v = jade(seed);
        let [nx, ny, nz] = v.dims;
        let mut empty_per_layer = vec![0usize; nz];
        for k in 0..nz {
            for j in 0..ny {
                for i in 0..nx {
                    let vox = v.voxel(i, j, k);
                    if vox.sigma_t == [0.0; 3] {
                        assert_eq!((vox.albedo, vox.g), ([0.0; 3], 0.0), "empty voxels are vacuum");
                        empty_per_layer[k] += 1;
                    } else {
                        // The green body and veins: sigma_t 2-6 /mm, albedo green highest on average.
                        assert!(vox.sigma_t.iter().all(|s| (2.0..=6.0).contains(s)), "{vox:?}");
                        assert!((0.1..=0.45).contains(&vox.g), "{vox:?}");
                    }
                }
            }
        }
        assert!(empty_per_layer[..nz - 4].iter().all(|&e| e == 0), "{empty_per_layer:?}");
        assert_eq!(empty_per_layer[0], 0);
        let layer = nx * ny;
        assert!(empty_per_layer[nz - 1] > layer / 4, "a bumpy top: {empty_per_layer:?}");
        assert!(empty_per_layer[nz - 1] < layer, "not all empty: {empty_per_layer:?}");
        assert!(empty_per_layer[nz - 1] > empty_per_layer[nz - 3], "{empty_per_layer:?}");
        let mean =
            |c: usize| v.albedo.iter().zip(&v.sigma_t).filter(|(_, s)| s[0] > 0.0).map(|(a, _)| a[c]).sum::<f32>();
        assert!(mean(1) > mean(2) && mean(2) > mean(0), "green highest");
        // Veins: some voxels well above the body's range.
        assert!(v.sigma_t.iter().any(|s| s[0] > 5.0), "no veins");
    }
}

#[test]
fn skin_has_an_absorbing_epidermis_over_skin1_dermis() {
    let v = skin(2);
    let [_, _, nz] = v.dims;
    assert!((0..v.len()).filter(|&n| v.sigma_t[n][0] == 0.0).all(|n| n / (64 * 64) >= nz - 3));
    // The bottom layer is dermis: skin1 with sigma_s = sigma_s' / (1 - 0.8).
    let b = v.voxel(10, 20, 0);
    assert!((b.sigma_t[0] - (0.74 / 0.2 + 0.032)).abs() < 0.02, "{b:?}");
    assert_eq!(b.g, 0.8);
    // Just below the surface: epidermis, far more absorbing in blue.
    let top = (0..nz).rev().map(|k| v.voxel(10, 20, k)).find(|x| x.sigma_t[0] > 0.0).unwrap();
    assert!(top.albedo[2] < b.albedo[2] - 0.02 && top.sigma_t[2] > 2.0 * b.sigma_t[2], "{top:?} vs {b:?}");
}

#[test]
fn homogeneous_slab_follows_the_table_formulas() {
    let spec = PresetSpec::Homogeneous { material: "skin1".into(), g: 0.5, dims: None, voxel_size_mm: None };
    let v = presets::build(&spec).unwrap();
    assert_eq!((v.dims, v.voxel_size), ([16, 16, 16], 0.05));
    let sigma_s = [2.0 * 0.74, 2.0 * 0.88, 2.0 * 1.01];
    let sigma_a = [0.032, 0.17, 0.48];
    for n in [0, 1000, v.len() - 1] {
        for c in 0..3 {
            let st = sigma_s[c] + sigma_a[c];
            assert!((v.sigma_t[n][c] - st).abs() < 1e-5, "{:?}", v.sigma_t[n]);
            assert!((v.albedo[n][c] - sigma_s[c] / st).abs() < 1e-6, "{:?}", v.albedo[n]);
        }
        assert_eq!(v.g[n], 0.5);
    }
    assert!(v.sigma_t.iter().all(|s| *s == v.sigma_t[0]), "a full, uniform slab");
    assert_eq!(spec.default_core(), "skin1");
}

#[test]
fn preset_table_defaults_and_errors() {
    assert_eq!(presets::MEASURED.len(), 12);
    let marble = presets::measured("marble").unwrap();
    assert_eq!((marble.sigma_s_prime, marble.sigma_a, marble.eta), ([2.19, 2.62, 3.00], [0.0021, 0.0041, 0.0071], 1.5));
    assert_eq!(presets::measured("ketchup").unwrap().sigma_a, [0.061, 0.97, 1.45]);
    assert!(presets::measured("jade").is_none());
    assert_eq!(PresetSpec::Jade { seed: 0, dims: None, voxel_size_mm: None }.default_core(), "marble");
    assert_eq!(PresetSpec::Skin { seed: 0, dims: None, voxel_size_mm: None }.default_core(), "skin1");
    for m in &presets::MEASURED {
        let spec =
            PresetSpec::Homogeneous { material: m.name.into(), g: 0.0, dims: Some([2, 2, 2]), voxel_size_mm: None };
        assert!(presets::build(&spec).is_ok(), "{}", m.name);
        assert_eq!(spec.default_core(), m.name);
    }
    let e =
        presets::build(&PresetSpec::Homogeneous { material: "jade".into(), g: 0.0, dims: None, voxel_size_mm: None });
    let e = e.unwrap_err();
    assert!(matches!(e, PresetError::UnknownMaterial { .. }) && e.to_string().contains("wholemilk"), "{e}");
    let e = presets::build(&PresetSpec::Jade { seed: 0, dims: Some([0, 4, 4]), voxel_size_mm: None }).unwrap_err();
    assert!(matches!(e, PresetError::Dims(_)), "{e}");
    let e = presets::build(&PresetSpec::Skin { seed: 0, dims: Some([2000, 2000, 2000]), voxel_size_mm: None });
    assert!(matches!(e, Err(PresetError::Dims(_))));
    let e = presets::build(&PresetSpec::Skin { seed: 0, dims: None, voxel_size_mm: Some(f64::NAN) }).unwrap_err();
    assert!(matches!(e, PresetError::VoxelSize(h) if h.is_nan()), "{e}");
    let e =
        presets::build(&PresetSpec::Homogeneous { material: "marble".into(), g: 1.0, dims: None, voxel_size_mm: None });
    assert_eq!(e, Err(PresetError::G(1.0)));
}

#[test]
fn presets_validate_at_odd_sizes_and_parse_from_json() {
    for dims in [[1, 1, 1], [3, 5, 2], [7, 2, 5], [33, 17, 9]] {
        for spec in [
            PresetSpec::Jade { seed: 4, dims: Some(dims), voxel_size_mm: Some(0.1) },
            PresetSpec::Skin { seed: 4, dims: Some(dims), voxel_size_mm: Some(0.1) },
        ] {
            let v = presets::build(&spec).unwrap();
            assert_eq!(v.dims, dims);
            // The bottom layer is never empty.
            assert!((0..dims[0] * dims[1]).all(|n| v.sigma_t[n][0] > 0.0), "{spec:?}");
        }
    }
    let spec: PresetSpec = serde_json::from_str(r#"{"name": "jade", "seed": 1}"#).unwrap();
    assert_eq!(spec, PresetSpec::Jade { seed: 1, dims: None, voxel_size_mm: None });
    let spec: PresetSpec = serde_json::from_str(r#"{"name": "homogeneous", "material": "apple"}"#).unwrap();
    assert_eq!(presets::build(&spec).unwrap().dims, [16, 16, 16]);
}
