//! Compression of a material for the GPU: the SVD of the local shell, the SH
//! projection of the environment shell, quantisation, the compressed-material
//! asset and the CPU evaluation of the compressed formulas.
//!
//! Test materials are built here: synthetic tables with a known low-rank
//! structure (exact answers) and a small precompute of the jade preset (real
//! structure and noise).

use glam::DVec3;
use srtf::asset::{self, AssetError};
use srtf::compress::{
    Channels, CompressError, Compressed, Format, Options, Packed, Projection, Quant, Rank, Shape, compress, curve,
    env::Projector, file,
};
use srtf::hemisphere::{Edge, Hemisphere};
use srtf::sh;
use srtf::transport::material::Tables;
use srtf::transport::{Precompute, Settings};
use srtf::volume::presets::{PresetSpec, build};
use std::sync::OnceLock;
use std::sync::atomic::AtomicBool;

const ALL_MODES: [Channels; 3] = [Channels::Stacked, Channels::Joint, Channels::PerChannel];

fn settings(texels: usize, n: usize, photons: u64) -> Settings {
    Settings {
        texels: [texels, texels],
        view_n: n,
        light_n: n,
        photons,
        light_group: n * n,
        batches: 4,
        direct_samples: 2,
        seed: 3,
        max_order: 0,
        // The unbiased estimator: these tolerances are set by its reported errors.
        estimator: srtf::transport::Estimator::Photon,
        gather: Default::default(),
    }
}

/// A deterministic hash to [0, 1).
fn hash(i: u64) -> f64 {
    let mut x = i.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0x5DEE_CE66;
    x ^= x >> 31;
    x = x.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x ^= x >> 29;
    (x >> 11) as f64 / (1u64 << 53) as f64
}

/// Synthetic tables of rank `rank` in every channel mode:
/// `f_shell(l, v, t, c) = sum_j a_j(v, l) b_j(t) gamma_c` (with `a`, `b`
/// random, `gamma` a colour), with views per group sharing the maps `b` (so
/// the rank is `rank` for any view grouping too). `f_core` and `f_back` are
/// random.
fn synthetic(texels: usize, n: usize, rank: usize) -> Tables {
    let s = settings(texels, n, 1);
    let (nt, nv, nl) = (texels * texels, n * n, n * n);
    let gamma = [0.9, 0.6, 0.3];
    let a = |j: usize, v: usize, l: usize| hash((j * 1000 + v * 37 + l) as u64) - 0.3;
    let b = |j: usize, t: usize| hash((7_000_000 + j * 10_000 + t) as u64) + if j == 0 { 1.0 } else { 0.0 };
    let mut f_shell = vec![0.0f32; nl * nv * nt * 3];
    for l in 0..nl {
        for v in 0..nv {
            for t in 0..nt {
                let x: f64 = (0..rank).map(|j| a(j, v, l) * b(j, t)).sum();
                for c in 0..3 {
                    f_shell[((l * nv + v) * nt + t) * 3 + c] = (x * gamma[c]) as f32;
                }
            }
        }
    }
    let f_core: Vec<f32> = (0..nv * nt * 3).map(|i| 0.2 + 0.5 * hash(9_000_000 + i as u64) as f32).collect();
    let f_back: Vec<f32> = (0..nt * 3).map(|i| 0.3 * hash(8_000_000 + i as u64) as f32).collect();
    Tables {
        settings: s,
        tile_mm: [1.0, 1.0],
        f_shell_se: vec![0.0; f_shell.len()],
        f_shell,
        f_core_se: vec![0.0; f_core.len()],
        f_core,
        f_irra: vec![0.0; nl * nt * 3],
        f_irra_se: vec![0.0; nl * nt * 3],
        f_back_se: vec![0.0; f_back.len()],
        f_back,
        f_irra_direct: None,
        events: 0,
        shell_depth_mm: None,
    }
}

/// A small precompute of the jade preset: 16x16 texels, 4x4 views and
/// lights (real structure, with Monte Carlo noise).
fn jade() -> &'static Tables {
    static T: OnceLock<Tables> = OnceLock::new();
    T.get_or_init(|| {
        let vol = build(&PresetSpec::Jade { seed: 5, dims: Some([16, 16, 8]), voxel_size_mm: Some(0.05) }).unwrap();
        Precompute::new(&vol, settings(16, 4, 400)).unwrap().run(&|_| {}, &AtomicBool::new(false)).unwrap()
    })
}

fn exact(k: usize, channels: Channels, view_block: usize) -> Options {
    Options { rank: Rank::Fixed(k), channels, view_block, quant: Quant::Fixed(Format::F32), ..Options::default() }
}

fn rel_rms(a: &[f32], b: &[f32]) -> f64 {
    let (mut num, mut den) = (0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        num += (*x as f64 - *y as f64).powi(2);
        den += (*y as f64).powi(2);
    }
    (num / den).sqrt()
}

#[test]
fn rank_k_synthetic_data_is_recovered_with_k_terms() {
    let t = synthetic(8, 4, 3);
    for mode in ALL_MODES {
        for block in [1, 2, 4] {
            let c = compress(&t, None, &exact(3, mode, block)).unwrap();
            let e = rel_rms(&c.decompressed_shell(), &t.f_shell);
            eprintln!("{mode:?} block {block}: k = 3 rel RMS {e:.2e}, report {:.2e}", c.report.local.rel_rms);
            assert!(e < 1e-6, "{mode:?} block {block}: rank-3 data with 3 terms has error {e}");
            assert!((c.report.local.rel_rms - e).abs() < 1e-6);
            // One term fewer cannot represent it.
            let c2 = compress(&t, None, &exact(2, mode, block)).unwrap();
            assert!(c2.report.local.rel_rms > 1e-3, "{mode:?}: 2 terms give {}", c2.report.local.rel_rms);
        }
    }
    // An error target picks the smallest k that meets it.
    let target = Options { rank: Rank::Target { rel_rms: 1e-5, max: 10 }, ..exact(1, Channels::Stacked, 1) };
    let c = compress(&t, None, &target).unwrap();
    assert_eq!(c.k, 3);
}

#[test]
fn error_falls_monotonically_with_terms_and_bands() {
    let t = jade();
    for (mode, block) in
        [(Channels::Stacked, 1), (Channels::Joint, 1), (Channels::PerChannel, 2), (Channels::Stacked, 4)]
    {
        let opts = Options { channels: mode, view_block: block, ..Options::default() };
        let cv = curve(t, &opts, 12, 6, Format::F16, None).unwrap();
        let local: Vec<f64> = cv.local.iter().map(|p| p.rel_rms).collect();
        let env: Vec<f64> = cv.env.iter().map(|p| p.rel_rms).collect();
        eprintln!("{mode:?} block {block}: local {local:.4?}\n  env {env:.4?}");
        for w in local.windows(2) {
            assert!(w[1] <= w[0] * (1.0 + 1e-9), "{mode:?}: local error rose with k: {local:?}");
        }
        assert!(local[11] < 0.8 * local[0], "{mode:?}: local error barely falls: {local:?}");
        for w in env.windows(2) {
            assert!(w[1] <= w[0] * (1.0 + 1e-9), "env error rose with bands: {env:?}");
        }
        assert!(env[5] < 0.8 * env[0], "env error barely falls: {env:?}");
        // Sizes grow with k and bands.
        assert!(cv.local.windows(2).all(|w| w[1].bytes > w[0].bytes));
        assert!(cv.env.windows(2).all(|w| w[1].bytes > w[0].bytes));
    }
    // The compressed material's own error (f32, no quantisation) falls with k too.
    let errs: Vec<f64> =
        (1..=6).map(|k| compress(t, None, &exact(k, Channels::Stacked, 1)).unwrap().report.local.rel_rms).collect();
    assert!(errs.windows(2).all(|w| w[1] <= w[0] * (1.0 + 1e-6)), "{errs:?}");
}

#[test]
fn a_shared_basis_trades_error_for_map_bytes() {
    let t = jade();
    let per_view = compress(t, None, &exact(6, Channels::Stacked, 1)).unwrap();
    let shared = compress(t, None, &exact(6, Channels::Stacked, 4)).unwrap();
    let blocks = compress(t, None, &exact(6, Channels::Stacked, 2)).unwrap();
    let (a, b, c) = (per_view.report.local.rel_rms, blocks.report.local.rel_rms, shared.report.local.rel_rms);
    eprintln!(
        "k = 6: per view {a:.4} ({} B), 2x2 blocks {b:.4} ({} B), all views {c:.4} ({} B)",
        per_view.report.local.bytes, blocks.report.local.bytes, shared.report.local.bytes
    );
    // Per-view SVD is optimal view by view; nested groupings can only lose.
    assert!(a <= b * (1.0 + 1e-6) && b <= c * (1.0 + 1e-6), "{a} {b} {c}");
    assert!(shared.maps.texels.len() * 16 == per_view.maps.texels.len());
    assert!(shared.report.local.bytes < per_view.report.local.bytes);
}

#[test]
fn reported_sizes_and_ratios_match_the_uploaded_bytes() {
    let t = jade();
    for opts in [
        Options::default(),
        Options { channels: Channels::Joint, view_block: 2, bands: 3, ..Options::default() },
        Options { quant: Quant::Fixed(Format::Unorm8), ..Options::default() },
    ] {
        let c = compress(t, Some("abc"), &opts).unwrap();
        let ups = c.uploads();
        let sum = |comp| ups.iter().filter(|u| u.component == comp).map(|u| u.data.len() as u64).sum::<u64>();
        use srtf::compress::Component::*;
        let r = &c.report;
        assert_eq!(sum(LocalShell), r.local.bytes);
        assert_eq!(sum(EnvShell), r.env.bytes);
        assert_eq!(sum(Core), r.core.bytes);
        let shell_raw = (t.f_shell.len() * 4) as u64;
        let core_raw = (t.f_core.len() * 4) as u64;
        assert_eq!(r.local.uncompressed_bytes, shell_raw);
        assert_eq!(r.core.uncompressed_bytes, core_raw);
        assert_eq!(r.local.ratio, shell_raw as f64 / sum(LocalShell) as f64);
        assert_eq!(r.env.ratio, shell_raw as f64 / sum(EnvShell) as f64);
        let all: u64 = ups.iter().map(|u| u.data.len() as u64).sum();
        assert_eq!(r.total.bytes, all);
        assert_eq!(r.total.ratio, (shell_raw + core_raw) as f64 / all as f64);
        assert_eq!(r.local_mode.bytes, sum(LocalShell) + sum(Core));
        // The texture sizes follow from the shapes and formats alone.
        for u in &ups {
            match u.kind {
                srtf::compress::UploadKind::Texels { format, width, height, layers } => {
                    assert_eq!(u.data.len(), width * height * layers * 4 * format.bytes(), "{}", u.name);
                }
                srtf::compress::UploadKind::Params { maps } => assert_eq!(u.data.len(), maps * 8),
            }
        }
        // The file carries exactly these bytes (plus header, f_back and the
        // container's framing).
        let bytes = c.encode();
        let d = asset::decode::<serde_json::Value>(&bytes, file::KIND, file::VERSION).unwrap();
        assert_eq!(d.payload.len() as u64, all + (t.f_back.len() * 4) as u64);
        let joined: Vec<u8> = ups.iter().flat_map(|u| u.data.iter().copied()).collect();
        assert_eq!(&d.payload[..joined.len()], &joined[..]);
    }
}

#[test]
fn quantisation_error_is_within_its_bound() {
    // Element level: maps of different ranges, a constant one, a zero one.
    let shape = Shape { units: 2, scalars: 3, width: 7, height: 5 };
    let len = shape.len();
    let logical: Vec<f32> = (0..shape.maps() * len)
        .map(|i| {
            let m = i / len;
            match m {
                2 => 0.25,
                4 => 0.0,
                _ => ((hash(i as u64) - 0.4) * 10f64.powi(m as i32 - 3)) as f32,
            }
        })
        .collect();
    for f in Format::ALL {
        let p = Packed::quantise(f, shape, &logical);
        for m in 0..shape.maps() {
            let xs = &logical[m * len..(m + 1) * len];
            let lo = xs.iter().copied().fold(f32::INFINITY, f32::min) as f64;
            let hi = xs.iter().copied().fold(f32::NEG_INFINITY, f32::max) as f64;
            let big = xs.iter().fold(0.0f64, |a, x| a.max(x.abs() as f64));
            // Half a code step for unorm, half an f16 ulp at the map's
            // largest magnitude (2^-11 relative), plus f32 rounding.
            let bound = match f {
                Format::Unorm8 => (hi - lo) / 510.0,
                Format::Unorm16 => (hi - lo) / 131_070.0,
                Format::F16 => big * 2f64.powi(-11),
                Format::F32 => 0.0,
            } + 4.0 * f32::EPSILON as f64 * big;
            for (i, &x) in xs.iter().enumerate() {
                let e = (p.value(m, i) as f64 - x as f64).abs();
                assert!(e <= bound, "{f:?} map {m} value {i}: error {e} over bound {bound}");
            }
        }
        // f16 maps whose largest magnitude is within [2^-14, 2^14] are
        // stored plain (all of these, 6e-4 to 60, and the zero map), others
        // normalised (the same maps times 1e-3 or 1e6).
        if f == Format::F16 {
            for m in 0..shape.maps() {
                let big = logical[m * len..(m + 1) * len].iter().fold(0.0f32, |a, x| a.max(x.abs()));
                let plain = (1.0 / 16384.0..=16384.0).contains(&big) || big == 0.0;
                assert_eq!((p.scale[m] == 1.0 && p.offset[m] == 0.0), plain, "map {m}: largest {big}");
            }
            let tiny: Vec<f32> = logical.iter().map(|x| x * 1e-3).collect();
            let huge: Vec<f32> = logical.iter().map(|x| x * 1e6).collect();
            assert!(!Packed::quantise(f, shape, &tiny).is_plain());
            assert!(!Packed::quantise(f, shape, &huge).is_plain());
        }
        assert_eq!(p.is_plain(), matches!(f, Format::F16 | Format::F32), "{f:?}");
        // The texels hold exactly the lanes the shape says, padding zero.
        assert_eq!(p.texels.len(), shape.layers() * len * 4 * f.bytes());
        let q = Packed::from_texels(f, shape, p.texels.clone(), &p.params()).unwrap();
        assert_eq!(q.values, p.values);
    }
    // Component level: the automatic choice keeps each array within the
    // tolerance, and the total error within the triangle inequality.
    let t = jade();
    let tol = 0.003;
    let c = compress(t, None, &Options { quant: Quant::Auto { tolerance: tol }, ..Options::default() }).unwrap();
    let r = &c.report;
    eprintln!("{}", serde_json::to_string_pretty(r).unwrap());
    for comp in [&r.local, &r.env, &r.core] {
        let added: f64 = comp.arrays.iter().map(|a| a.quantisation_rel_rms).sum();
        for a in &comp.arrays {
            assert!(a.quantisation_rel_rms <= tol, "{}: {}", a.name, a.quantisation_rel_rms);
        }
        assert!(comp.rel_rms <= comp.rel_rms_unquantised + added + 1e-6, "{comp:?}");
        assert!(comp.rel_rms >= comp.rel_rms_unquantised - added - 1e-6, "{comp:?}");
    }
    // The default's per-pixel arrays are plain f16 (no parameters for the
    // renderer to load), within the tolerance; the shell SH is the smallest
    // format that meets it, as `Smallest` picks for every array.
    let small =
        compress(t, None, &Options { quant: Quant::Smallest { tolerance: tol }, ..Options::default() }).unwrap();
    for p in [&c.maps, &c.weights, &c.core] {
        assert!(p.format == Format::F16 && p.is_plain(), "{:?} {:?}", p.format, p.shape);
    }
    assert_eq!(c.sh, small.sh);
    for a in small.report.local.arrays.iter().chain(&small.report.core.arrays) {
        assert!(a.quantisation_rel_rms <= tol, "{}: {}", a.name, a.quantisation_rel_rms);
    }
    // Beyond 8 terms plain f16 weights would not fit the renderer's
    // uniform buffers: they keep the smallest format, the maps go plain.
    let k12 = compress(t, None, &Options { rank: Rank::Fixed(12), ..Options::default() }).unwrap();
    assert!(k12.maps.is_plain() && !k12.weights.is_plain(), "{:?} {:?}", k12.maps.format, k12.weights.format);
    // The smallest formats are smaller, and here less exact.
    assert!(small.maps.texels.len() < c.maps.texels.len());
    assert!(small.report.core.rel_rms > c.report.core.rel_rms);
    // Unorm8 everywhere is measurably worse than f32 everywhere.
    let c8 = compress(t, None, &Options { quant: Quant::Fixed(Format::Unorm8), ..Options::default() }).unwrap();
    let c32 = compress(t, None, &Options { quant: Quant::Fixed(Format::F32), ..Options::default() }).unwrap();
    assert!(c8.report.core.rel_rms > 10.0 * c32.report.core.rel_rms.max(1e-9));
    assert!(c8.report.local.arrays[0].quantisation_rel_rms > 0.0);
}

#[test]
fn the_asset_round_trips_and_refuses_bad_files() {
    let t = jade();
    let c = compress(t, Some("source-id"), &Options { view_block: 2, ..Options::default() }).unwrap();
    let bytes = c.encode();
    let (d, id) = Compressed::decode(&bytes).unwrap();
    assert_eq!(id, asset::content_id(&bytes));
    assert_eq!(d.maps, c.maps);
    assert_eq!(d.weights, c.weights);
    assert_eq!(d.sh, c.sh);
    assert_eq!(d.core, c.core);
    assert_eq!(d.f_back, c.f_back);
    // serde_json parses floats to within an ulp, not always exactly.
    assert!(close(&serde_json::to_value(&d.report).unwrap(), &serde_json::to_value(&c.report).unwrap()));
    assert_eq!(d.source_id.as_deref(), Some("source-id"));
    assert_eq!((d.k, d.bands, d.view_block, d.channels), (c.k, c.bands, c.view_block, c.channels));
    assert_eq!(d.eval_local(5, DVec3::new(0.3, 0.2, 0.9), DVec3::new(-0.4, 0.1, 0.8)), {
        c.eval_local(5, DVec3::new(0.3, 0.2, 0.9), DVec3::new(-0.4, 0.1, 0.8))
    });
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("jade.cmat");
    let sid = c.save(&path).unwrap();
    let (l, lid) = Compressed::load(&path).unwrap();
    assert_eq!((sid, l.maps), (lid, c.maps.clone()));

    // Corruption: every kind is an error naming it, none a panic.
    let mut flipped = bytes.clone();
    flipped[bytes.len() / 2] ^= 0x10;
    assert!(matches!(Compressed::decode(&flipped), Err(CompressError::Asset(AssetError::Checksum))));
    for cut in [0, 7, 30, bytes.len() / 2, bytes.len() - 1] {
        assert!(Compressed::decode(&bytes[..cut]).is_err(), "cut at {cut}");
    }
    let material = t.encode(None);
    assert!(matches!(Compressed::decode(&material), Err(CompressError::Asset(AssetError::WrongKind { .. }))));
    let mut newer = bytes.clone();
    newer[8] = 9;
    assert!(matches!(Compressed::decode(&newer), Err(CompressError::Asset(AssetError::Version { .. }))));

    // Well-formed containers with bad contents (valid checksums).
    let parts = asset::decode::<serde_json::Value>(&bytes, file::KIND, file::VERSION).unwrap();
    let reencode = |h: &serde_json::Value, p: &[u8]| asset::encode(file::KIND, file::VERSION, h, p);
    let with = |edit: &dyn Fn(&mut serde_json::Value)| {
        let mut h = parts.header.clone();
        edit(&mut h);
        Compressed::decode(&reencode(&h, &parts.payload))
    };
    type Edit = Box<dyn Fn(&mut serde_json::Value)>;
    let cases: Vec<(&str, Edit)> = vec![
        ("k", Box::new(|h| h["k"] = 7.into())),
        ("k zero", Box::new(|h| h["k"] = 0.into())),
        ("huge texels", Box::new(|h| h["texels"] = serde_json::json!([4000, 4000]))),
        ("zero views", Box::new(|h| h["view_n"] = 0.into())),
        ("bands", Box::new(|h| h["bands"] = 40.into())),
        ("shape", Box::new(|h| h["arrays"][1]["shape"]["width"] = 5.into())),
        ("format", Box::new(|h| h["arrays"][0]["format"] = "f32".into())),
        ("unknown format", Box::new(|h| h["arrays"][0]["format"] = "bc7".into())),
        ("name", Box::new(|h| h["arrays"][2]["name"] = "other".into())),
        ("missing array", Box::new(|h| h["arrays"].as_array_mut().unwrap().truncate(3))),
        ("tile", Box::new(|h| h["tile_mm"] = serde_json::json!([0.0, 1.0]))),
        ("unknown field", Box::new(|h| h["extra"] = 1.into())),
    ];
    for (what, edit) in cases {
        let r = with(&*edit);
        eprintln!("{what}: {}", r.as_ref().err().map(|e| e.to_string()).unwrap_or_default());
        assert!(r.is_err(), "{what} was accepted");
    }
    // Payload: one byte short, one too many, a NaN scale, a NaN in f_back.
    let short = &parts.payload[..parts.payload.len() - 1];
    assert!(matches!(Compressed::decode(&reencode(&parts.header, short)), Err(CompressError::Asset(_))));
    let mut long = parts.payload.clone();
    long.push(0);
    assert!(Compressed::decode(&reencode(&parts.header, &long)).is_err());
    let params_at = c.maps.texels.len();
    let mut nan = parts.payload.clone();
    nan[params_at..params_at + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    let e = Compressed::decode(&reencode(&parts.header, &nan)).unwrap_err();
    assert!(e.to_string().contains("shell_maps"), "{e}");
    let mut nan_back = parts.payload.clone();
    let n = nan_back.len();
    nan_back[n - 4..].copy_from_slice(&f32::INFINITY.to_le_bytes());
    assert!(Compressed::decode(&reencode(&parts.header, &nan_back)).is_err());
    // An f16 NaN code in a texel.
    let h16 = {
        let c16 = compress(t, None, &Options { quant: Quant::Fixed(Format::F16), ..Options::default() }).unwrap();
        c16.encode()
    };
    let p16 = asset::decode::<serde_json::Value>(&h16, file::KIND, file::VERSION).unwrap();
    let mut bad16 = p16.payload.clone();
    bad16[0..2].copy_from_slice(&half::f16::NAN.to_bits().to_le_bytes());
    assert!(Compressed::decode(&reencode(&p16.header, &bad16)).is_err());
    assert!(Compressed::load(&dir.path().join("missing.cmat")).is_err());
}

/// JSON values equal up to 1e-12 relative in every number.
fn close(a: &serde_json::Value, b: &serde_json::Value) -> bool {
    use serde_json::Value::*;
    match (a, b) {
        (Number(x), Number(y)) => {
            let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
            (x - y).abs() <= 1e-12 * x.abs().max(y.abs())
        }
        (Array(x), Array(y)) => x.len() == y.len() && x.iter().zip(y).all(|(p, q)| close(p, q)),
        (Object(x), Object(y)) => x.len() == y.len() && x.iter().all(|(k, v)| y.get(k).is_some_and(|w| close(v, w))),
        _ => a == b,
    }
}

#[test]
fn cpu_evaluation_at_sampled_directions_equals_the_decompressed_table() {
    for (t, quant) in [(synthetic(6, 4, 4), Quant::Fixed(Format::Unorm8)), (jade().clone(), Quant::Fixed(Format::F16))]
    {
        for mode in ALL_MODES {
            for block in [1, 2, 4] {
                let c = compress(
                    &t,
                    None,
                    &Options { rank: Rank::Fixed(3), channels: mode, view_block: block, quant, ..Options::default() },
                )
                .unwrap();
                let table = c.decompressed_shell();
                let (views, lights) = (Hemisphere::new(c.view_n), Hemisphere::new(c.light_n));
                let (nv, nt) = (views.count(), c.texel_count());
                let scale = table.iter().fold(0.0f64, |a, x| a.max(x.abs() as f64));
                let mut worst = 0.0f64;
                for l in 0..lights.count() {
                    for v in 0..nv {
                        for tex in (0..nt).step_by(5) {
                            let f = c.eval_local(tex, views.direction(v), lights.direction(l));
                            let s = c.eval_local_sample(tex, v, l);
                            for ch in 0..3 {
                                let x = table[((l * nv + v) * nt + tex) * 3 + ch] as f64;
                                worst = worst.max((f[ch] - x).abs()).max((s[ch] - x).abs());
                            }
                        }
                    }
                }
                // Lookups at sample directions weigh the sample by 1 - 1e-9 or
                // so (the map's round trip); the table is f32.
                assert!(worst <= 1e-6 * scale, "{mode:?} block {block}: worst {worst} of {scale}");
                // A light below the horizon gives nothing.
                assert_eq!(c.eval_local(0, DVec3::Z, DVec3::new(0.3, 0.0, -0.2)), [0.0; 3]);
            }
        }
    }
}

/// Between samples, the compressed lookup is the same bilinear interpolation
/// of the table as the hemisphere's own lookups (for exact low-rank data,
/// where the compressed table equals the original).
#[test]
fn cpu_evaluation_between_samples_interpolates_the_table() {
    let t = synthetic(4, 4, 2);
    let c = compress(&t, None, &exact(2, Channels::Stacked, 2)).unwrap();
    let (views, lights) = (Hemisphere::new(4), Hemisphere::new(4));
    let (nv, nt) = (16, 16);
    let mut worst = 0.0f64;
    for i in 0..40 {
        let dir = |s: u64| {
            let (u, w) = (hash(s), hash(s + 1));
            let z = 0.02 + 0.98 * u;
            let r = (1.0 - z * z).sqrt();
            DVec3::new(r * (std::f64::consts::TAU * w).cos(), r * (std::f64::consts::TAU * w).sin(), z)
        };
        let (wv, wl) = (dir(100 + 2 * i), dir(500 + 2 * i));
        let tex = (i as usize * 7) % nt;
        let f = c.eval_local(tex, wv, wl);
        for ch in 0..3 {
            let mut want = 0.0;
            for (v, bv) in views.lookup(wv, Edge::Linear) {
                for (l, al) in lights.lookup(wl, Edge::Zero) {
                    want += bv * al * t.f_shell[((l * nv + v) * nt + tex) * 3 + ch] as f64;
                }
            }
            worst = worst.max((f[ch] - want).abs());
        }
    }
    assert!(worst < 1e-5, "worst {worst}");
}

/// The environment mode's dot product is the integral of the local mode's
/// interpolated `f_shell` against the environment, exactly for a light
/// within the stored bands (the `Interpolant` projection), and the
/// environment evaluation interpolates views like the local one.
#[test]
fn environment_dot_product_integrates_the_local_interpolant() {
    let t = synthetic(4, 4, 2);
    let c = compress(&t, None, &Options { bands: 3, ..exact(2, Channels::Stacked, 1) }).unwrap();
    let mid =
        compress(&t, None, &Options { bands: 3, projection: Projection::Midpoint, ..exact(2, Channels::Stacked, 1) })
            .unwrap();
    // A smooth environment within 3 bands, different per channel.
    let env = |d: DVec3, ch: usize| 1.0 + 0.4 * d.z + 0.3 * d.x * (ch as f64) - 0.2 * d.y * d.z + 0.1 * d.x * d.x;
    let q = sh::sphere_quadrature(8);
    let light_sh: [Vec<f64>; 3] = std::array::from_fn(|ch| sh::project(3, q.iter().copied(), |d| env(d, ch)).unwrap());
    // The integral over the upper hemisphere by a fine midpoint rule in
    // (theta, phi): the integrand is continuous but kinked along the
    // interpolant's cell edges, so the rule converges at second order
    // (measured error about 1e-6 at this resolution).
    let (nth, nph) = (300, 600);
    let mut worst = 0.0f64;
    let mut worst_mid = 0.0f64;
    for (tex, v) in [(0usize, 5usize), (7, 0), (13, 10)] {
        let wv = c.views().direction(v);
        let mut integral = [0.0; 3];
        for i in 0..nth {
            let th = (i as f64 + 0.5) / nth as f64 * std::f64::consts::FRAC_PI_2;
            let dw = th.sin() * (std::f64::consts::FRAC_PI_2 / nth as f64) * (std::f64::consts::TAU / nph as f64);
            for j in 0..nph {
                let ph = (j as f64 + 0.5) / nph as f64 * std::f64::consts::TAU;
                let d = DVec3::new(th.sin() * ph.cos(), th.sin() * ph.sin(), th.cos());
                let f = c.eval_local(tex, wv, d);
                for ch in 0..3 {
                    integral[ch] += f[ch] * env(d, ch) * dw;
                }
            }
        }
        let e = c.eval_env(tex, wv, &light_sh);
        let em = mid.eval_env(tex, wv, &light_sh);
        let es = c.eval_env_sample(tex, v, &light_sh);
        assert!((0..3).all(|ch| (e[ch] - es[ch]).abs() <= 1e-12 * es[ch].abs()), "{e:?} {es:?}");
        for ch in 0..3 {
            worst = worst.max(((e[ch] - integral[ch]) / integral[ch]).abs());
            worst_mid = worst_mid.max(((em[ch] - integral[ch]) / integral[ch]).abs());
        }
    }
    eprintln!(
        "env dot product vs integral of the local interpolant: interpolant {worst:.2e}, midpoint {worst_mid:.2e}"
    );
    assert!(worst < 1e-4, "interpolant projection: {worst}");
    assert!(worst_mid > 10.0 * worst, "the midpoint rule should differ measurably: {worst_mid}");
    // Between view samples: the same view interpolation as the local mode.
    let wv = DVec3::new(0.2, -0.1, 0.97).normalize();
    let e = c.eval_env(3, wv, &light_sh);
    let mut want = [0.0; 3];
    for (v, b) in c.views().lookup(wv, Edge::Linear) {
        let s = c.eval_env_sample(3, v, &light_sh);
        for ch in 0..3 {
            want[ch] += b * s[ch];
        }
    }
    assert_eq!(e, want);
}

/// Which projection of the light samples is closer to the true function's
/// SH coefficients: measured on a smooth, shell-like function of the light
/// direction (`mu_l` times a forward lobe, vanishing at the horizon like
/// `f_shell` per unit `E_perp`), sampled on the hemisphere grid.
#[test]
fn interpolant_and_midpoint_projections_measured_against_the_true_function() {
    let f = |d: DVec3| d.z * (1.0 + 0.8 * d.x + 0.5 * d.x * d.x) / (1.2 - 0.5 * d.y);
    for n in [4usize, 8] {
        let hemi = Hemisphere::new(n);
        let pr = Projector::new(&hemi, 4).unwrap();
        assert!((pr.solid_angle - 2.0 * std::f64::consts::PI).abs() < 1e-9, "{}", pr.solid_angle);
        let samples: Vec<f64> = hemi.directions().iter().map(|d| f(*d)).collect();
        let q = sh::sphere_quadrature(200);
        let truth = sh::project(4, q.iter().copied(), |d| if d.z > 0.0 { f(d) } else { 0.0 }).unwrap();
        let apply = |m: &[f64]| -> Vec<f64> {
            (0..16).map(|i| (0..hemi.count()).map(|l| m[i * hemi.count() + l] * samples[l]).sum()).collect()
        };
        let err = |c: &[f64]| {
            let num: f64 = c.iter().zip(&truth).map(|(a, b)| (a - b).powi(2)).sum();
            (num / truth.iter().map(|b| b * b).sum::<f64>()).sqrt()
        };
        let (ei, em) = (err(&apply(&pr.interpolant)), err(&apply(&pr.midpoint)));
        eprintln!("n = {n}: coefficient error vs the true function: interpolant {ei:.4}, midpoint {em:.4}");
        // Measured: 13 % / 5.6 % at 4x4, 3.6 % / 1.1 % at 8x8. Bilinear
        // interpolation of a concave function sits below it by about three
        // times the midpoint rule's error, so the interpolant (what the local
        // mode's lookups render) is farther from the true function than the
        // midpoint rule; both converge at second order.
        assert!(em < ei, "n = {n}: midpoint {em} should be closer than the interpolant {ei}");
        assert!(ei < if n == 8 { 0.05 } else { 0.2 }, "{ei}");
    }
}

/// The scale of the environment shell's sphere measure: the clamped cosine
/// alone, the smoothest shell-like function, keeps 8.8 % relative L2 error
/// over the sphere at 4 bands (its band-3 coefficient is zero and its
/// higher bands are not), as the report's documentation says.
#[test]
fn clamped_cosine_sets_the_scale_of_the_sphere_measure() {
    let q = sh::sphere_quadrature(256);
    let c = sh::project(4, q.iter().copied(), |d| d.z.max(0.0)).unwrap();
    let kept: f64 = c.iter().map(|x| x * x).sum();
    let err = (1.0 - kept / (2.0 * std::f64::consts::PI / 3.0)).sqrt();
    eprintln!("clamped cosine, 4 bands: sphere error {err:.4}");
    assert!((err - 0.088).abs() < 0.001, "{err}");
}

#[test]
fn bad_options_and_tables_are_refused() {
    let t = synthetic(4, 2, 1);
    for bad in [
        Options { rank: Rank::Fixed(0), ..Options::default() },
        Options { bands: 0, ..Options::default() },
        Options { bands: sh::MAX_BANDS + 1, ..Options::default() },
        Options { view_block: 0, ..Options::default() },
        Options { rank: Rank::Target { rel_rms: f64::NAN, max: 4 }, ..Options::default() },
        Options { quant: Quant::Auto { tolerance: -1.0 }, ..Options::default() },
    ] {
        assert!(matches!(compress(&t, None, &bad), Err(CompressError::Option(_))), "{bad:?}");
    }
    let mut short = t.clone();
    short.f_core.pop();
    assert!(matches!(compress(&short, None, &Options::default()), Err(CompressError::Tables(_))));
    let mut nan = t.clone();
    nan.f_shell[3] = f32::NAN;
    assert!(matches!(compress(&nan, None, &Options::default()), Err(CompressError::NotFinite(_))));
    // k beyond the rank is clamped, not an error.
    let c = compress(&t, None, &exact(1000, Channels::Stacked, 1)).unwrap();
    assert_eq!(c.k, 12);
}

/// The error/ratio curve of a material file, for the benchmark's figures:
/// `SRTF_CURVE_MATERIAL=path [SRTF_CURVE_REFERENCE=path] [SRTF_CURVE_K=16]
/// cargo test --test compress -- --ignored --nocapture`.
#[test]
#[ignore = "needs a material file (SRTF_CURVE_MATERIAL)"]
fn curve_of_a_material_file() {
    let Ok(path) = std::env::var("SRTF_CURVE_MATERIAL") else { return };
    let (t, _, id) = Tables::load(std::path::Path::new(&path)).unwrap();
    let reference =
        std::env::var("SRTF_CURVE_REFERENCE").ok().map(|p| Tables::load(std::path::Path::new(&p)).unwrap().0);
    let k_max: usize = std::env::var("SRTF_CURVE_K").ok().and_then(|s| s.parse().ok()).unwrap_or(16);
    let r4 = |x: Option<f64>| x.map(|x| format!("{x:.4}")).unwrap_or_default();
    let configs = [
        (Channels::Stacked, 1),
        (Channels::Stacked, 2),
        (Channels::Stacked, t.settings.view_n),
        (Channels::Joint, 1),
        (Channels::PerChannel, 1),
    ];
    for (i, (mode, block)) in configs.into_iter().enumerate() {
        let opts = Options { channels: mode, view_block: block, ..Options::default() };
        let t0 = std::time::Instant::now();
        let cv = curve(&t, &opts, k_max, if i == 0 { 6 } else { 1 }, Format::F16, reference.as_ref()).unwrap();
        println!(
            "{mode:?}, view_block {block} ({:.1} s): k, bytes (f16), ratio, rel RMS, vs reference, vs truth (est.)",
            t0.elapsed().as_secs_f64()
        );
        for p in &cv.local {
            let (rr, rt) = (r4(p.rel_rms_reference), r4(p.rel_rms_truth));
            println!("  k {:2} {:10} {:7.1} {:.4} {rr} {rt}", p.k, p.bytes, p.ratio, p.rel_rms);
        }
        if i == 0 {
            println!("  env: bands, bytes (f16), ratio, rel RMS (sphere), upper hemisphere, vs reference");
            for p in &cv.env {
                let rr = r4(p.rel_rms_reference);
                println!(
                    "  b {:2} {:10} {:7.1} {:.4} {:.4} {rr}",
                    p.bands, p.bytes, p.ratio, p.rel_rms, p.rel_rms_upper
                );
            }
            println!(
                "  source vs reference: samples {}, sphere {}; source vs truth (est.) {}; core bytes (f16) {}",
                r4(cv.source_vs_reference),
                r4(cv.source_vs_reference_sphere),
                r4(cv.source_vs_truth),
                cv.core_bytes
            );
        }
    }
    for opts in [
        Options::default(),
        Options { quant: Quant::Auto { tolerance: 0.002 }, ..Options::default() },
        Options { projection: Projection::Midpoint, ..Options::default() },
        Options { view_block: 2, ..Options::default() },
        Options { view_block: t.settings.view_n, rank: Rank::Fixed(16), ..Options::default() },
    ] {
        let t0 = std::time::Instant::now();
        let c = compress(&t, Some(&id), &opts).unwrap();
        let r = &c.report;
        println!(
            "compress {:?} block {} {:?} {:?} ({:.1} s): total {} B ratio {:.2} (local mode {:.1}, env mode {:.2}), env upper {:.4}",
            opts.rank,
            opts.view_block,
            opts.projection,
            opts.quant,
            t0.elapsed().as_secs_f64(),
            r.total.bytes,
            r.total.ratio,
            r.local_mode.ratio,
            r.env_mode.ratio,
            r.env_upper_rel_rms
        );
        for (name, comp) in [("local", &r.local), ("env", &r.env), ("core", &r.core)] {
            let arrays: Vec<String> = comp
                .arrays
                .iter()
                .map(|a| format!("{} {:?} {} B +{:.5}", a.name, a.format, a.bytes, a.quantisation_rel_rms))
                .collect();
            println!(
                "  {name}: {} B ratio {:.1}, rel RMS {:.4} (unquantised {:.4}); {}",
                comp.bytes,
                comp.ratio,
                comp.rel_rms,
                comp.rel_rms_unquantised,
                arrays.join(", ")
            );
        }
    }
}

/// What the environment shell's SH truncation costs a frame, as opposed to
/// the function: the shell term under an environment is the integral of
/// `f_shell` against the light, and truncating `f_shell` to `b` bands only
/// loses the part of that integral where both the kernel and the light lie
/// above band `b`. Measured on the jade fixture (uncompressed in its light
/// dependence: k = all terms, f32) against the integral of the local
/// interpolant by a fine midpoint rule, for a smooth sky and for a sky with
/// a sun-like lobe (about 20 degrees wide) at 40 degrees from the zenith,
/// relative RMS over every 8th texel and every view sample. Measured: the
/// smooth sky sits at the midpoint rule's own floor (1.4e-3) from 2 bands
/// on; the sun lobe gives 3.1 / 0.62 / 1.0 / 0.67 % at 2 / 3 / 4 / 6 bands
/// (not monotone: the lost part is the product of two truncation
/// residuals, which oscillates in sign), against 33 / 24 / 17 / 12 % for
/// the function. The assertion: from 3 bands on the frame error is below a
/// tenth of the function's.
#[test]
fn environment_frames_see_less_error_than_the_function_measure() {
    let t = jade();
    let n_l = t.settings.light_n * t.settings.light_n;
    let sun = DVec3::new(0.64, 0.0, 0.77).normalize();
    let skies: [(&str, Box<dyn Fn(DVec3, usize) -> f64>); 2] = [
        ("smooth sky", Box::new(|d: DVec3, ch: usize| 0.4 + 0.3 * d.z + 0.1 * ch as f64 * d.x)),
        (
            "sky and sun lobe",
            Box::new(move |d: DVec3, ch: usize| {
                0.3 + 0.2 * d.z + (4.0 - 0.5 * ch as f64) * (-(1.0 - d.dot(sun)) / 0.03).exp()
            }),
        ),
    ];
    let (nth, nph) = (45, 90);
    // Every 8th texel, every view sample: 512 integrals per sky.
    let texels: Vec<usize> = (0..t.settings.texels[0] * t.settings.texels[1]).step_by(8).collect();
    let full = compress(t, None, &exact(n_l, Channels::Stacked, 1)).unwrap();
    let n_v = full.views().directions().len();
    let mut rows = Vec::new();
    for (name, sky) in &skies {
        // The integral of the local interpolant against the sky (it does not depend on the bands).
        let mut exact_int = vec![[0.0f64; 3]; n_v * texels.len()];
        for v in 0..n_v {
            let wv = full.views().direction(v);
            for (ti, &tex) in texels.iter().enumerate() {
                let acc = &mut exact_int[v * texels.len() + ti];
                for i in 0..nth {
                    let th = (i as f64 + 0.5) / nth as f64 * std::f64::consts::FRAC_PI_2;
                    let dw =
                        th.sin() * (std::f64::consts::FRAC_PI_2 / nth as f64) * (std::f64::consts::TAU / nph as f64);
                    for j in 0..nph {
                        let ph = (j as f64 + 0.5) / nph as f64 * std::f64::consts::TAU;
                        let d = DVec3::new(th.sin() * ph.cos(), th.sin() * ph.sin(), th.cos());
                        let f = full.eval_local(tex, wv, d);
                        for ch in 0..3 {
                            acc[ch] += f[ch] * sky(d, ch) * dw;
                        }
                    }
                }
            }
        }
        for bands in [2usize, 3, 4, 6] {
            let opts = Options { bands, ..exact(n_l, Channels::Stacked, 1) };
            let c = compress(t, None, &opts).unwrap();
            let q = sh::sphere_quadrature(96);
            let light_sh: [Vec<f64>; 3] =
                std::array::from_fn(|ch| sh::project(bands, q.iter().copied(), |d| sky(d, ch)).unwrap());
            let (mut num, mut den) = (0.0f64, 0.0f64);
            for v in 0..n_v {
                for (ti, &tex) in texels.iter().enumerate() {
                    let want = exact_int[v * texels.len() + ti];
                    let e = c.eval_env_sample(tex, v, &light_sh);
                    for ch in 0..3 {
                        num += (e[ch] - want[ch]).powi(2);
                        den += want[ch].powi(2);
                    }
                }
            }
            let frame = (num / den).sqrt();
            let sphere = c.report.env.rel_rms;
            eprintln!("{name}, {bands} bands: frame rel RMS {frame:.4}, function (sphere measure) {sphere:.4}");
            rows.push((name.to_string(), bands, frame, sphere));
            if bands >= 3 {
                assert!(frame < 0.1 * sphere, "{name}, {bands} bands: frame {frame} vs function {sphere}");
            }
        }
    }
    assert_eq!(rows.len(), 8);
}

/// What compression costs a rendered frame, local mode: the CPU twin of
/// the GPU renderer on the compressed material against the CPU model
/// renderer on the uncompressed tables (`srtf::object::render`), same
/// object, camera and light, shadow rays in both, one ray per pixel
/// centre. Both see the same (noisy) tables, so the difference is
/// compression alone. Pixels: covered in both, texel unambiguous.
/// `SRTF_FRAME_MATERIAL=jade.srtfmat cargo test --release --test compress
/// frame_cost -- --ignored --nocapture`; figures in BENCHMARKS.md.
#[test]
#[ignore = "needs a material file (SRTF_FRAME_MATERIAL)"]
fn frame_cost_of_compression() {
    use srtf::reference::DirectionalLight;
    use srtf::render::{FrameParams, bounds, cpu, framing_camera};
    let Ok(path) = std::env::var("SRTF_FRAME_MATERIAL") else { return };
    let (t, _, id) = Tables::load(std::path::Path::new(&path)).unwrap();
    let mesh = srtf::mesh::builtin::Builtin::Torus.mesh();
    let core = srtf::scene::HomogeneousCore::measured("marble", 0.0).unwrap();
    let object = srtf::object::ObjectAsset::precompute(
        mesh,
        &t,
        &id,
        &core,
        // The classical kernel: it reads no unscattered f_irra, so older
        // material files serve too, and compression does not touch L_c.
        &{
            let mut o = srtf::object::ObjectSettings::default();
            o.core.kernel = srtf::core::slab::CoreKernel::Classical;
            o
        },
        &|_| {},
        &AtomicBool::new(false),
    )
    .unwrap();
    let (w, h) = (160, 120);
    let camera = framing_camera(&object.mesh, DVec3::new(0.0, 0.6, 0.8).normalize(), DVec3::Y);
    let light = DirectionalLight { direction: DVec3::new(0.4, 1.0, 0.6).normalize(), irradiance: [1.0; 3] };
    let (centre, radius) = bounds(&object.mesh);
    let rays = srtf::reference::mesh::CameraRays::new(&camera, centre, radius, w as f64 / h as f64).unwrap();
    let model = srtf::object::render::render(
        &object,
        &t,
        &[light],
        &rays,
        w,
        h,
        &srtf::object::render::ModelOptions { supersample: 1, ..Default::default() },
    );
    let mut params = FrameParams::local(camera, w as u32, h as u32, light);
    params.shadows = true;
    println!("k, quantisation: total ratio, local-mode ratio, frame rel RMS R/G/B, mean ratio");
    let n_l = t.settings.light_n * t.settings.light_n;
    let auto = Options::default().quant;
    let stacked = Options::default().channels;
    for (k, quant, channels) in [
        (n_l, Quant::Fixed(Format::F32), stacked),
        (4, auto, stacked),
        (8, auto, stacked),
        (12, auto, stacked),
        (16, auto, stacked),
        (24, auto, stacked),
        (8, Quant::Fixed(Format::F32), stacked),
        // The fewest bytes: unorm8 with per-view parameters where the
        // default stores plain f16.
        (8, Quant::Smallest { tolerance: 0.005 }, stacked),
        // The other channel layouts at the default k (their weights or
        // maps carry one channel where the default's carry three).
        (8, auto, Channels::Joint),
        (8, auto, Channels::PerChannel),
        (4, auto, Channels::PerChannel),
    ] {
        let opts = Options { rank: Rank::Fixed(k), quant, channels, ..Options::default() };
        let c = compress(&t, Some(&id), &opts).unwrap();
        let f = cpu::render(&object, &c, &params).unwrap();
        let (mut num, mut den, mut sa, mut sb) = ([0.0f64; 3], [0.0f64; 3], [0.0f64; 3], [0.0f64; 3]);
        let mut n = 0;
        for p in 0..w * h {
            if f.triangle[p] == 0 || f.ambiguous[p] || model.coverage[p] < 1.0 {
                continue;
            }
            n += 1;
            for ch in 0..3 {
                let (a, b) = (f.image.data[p][ch] as f64, model.image.data[p][ch] as f64);
                num[ch] += (a - b).powi(2);
                den[ch] += b * b;
                sa[ch] += a;
                sb[ch] += b;
            }
        }
        let rel: Vec<String> = (0..3).map(|ch| format!("{:.4}", (num[ch] / den[ch]).sqrt())).collect();
        let ratio: Vec<String> = (0..3).map(|ch| format!("{:.4}", sa[ch] / sb[ch])).collect();
        println!(
            "k {k:2} {quant:?} {channels:?}: {:.2}:1, local {:.2}:1, frame {} (mean ratio {}), {n} pixels",
            c.report.total.ratio,
            c.report.local_mode.ratio,
            rel.join("/"),
            ratio.join("/")
        );
    }
}
