//! Environment maps: EXR and Radiance HDR in, SH out, with the rotation and
//! the ringing window; bad files refused.

use glam::DVec3;
use srtf::envmap::{EnvError, EnvFormat, EnvSettings, WindowSpec, decode, project};
use srtf::image_io::{Image, write_exr};
use srtf::sh;

/// An equirectangular map of `f(direction)` at pixel centres.
fn map(w: usize, h: usize, f: impl Fn(DVec3) -> [f32; 3]) -> Image {
    let mut img = Image::filled(w, h, [0.0; 3]);
    for y in 0..h {
        for x in 0..w {
            let d = sh::equirect_direction((x as f64 + 0.5) / w as f64, (y as f64 + 0.5) / h as f64);
            img.data[y * w + x] = f(d);
        }
    }
    img
}

fn exr_bytes(img: &Image) -> Vec<u8> {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("env.exr");
    write_exr(&p, img).unwrap();
    std::fs::read(&p).unwrap()
}

fn hdr_bytes(img: &Image) -> Vec<u8> {
    let mut out = Vec::new();
    let px: Vec<image::Rgb<f32>> = img.data.iter().map(|p| image::Rgb(*p)).collect();
    image::codecs::hdr::HdrEncoder::new(&mut out).encode(&px, img.width, img.height).unwrap();
    out
}

#[test]
fn constant_environment_in_both_formats() {
    let img = map(128, 64, |_| [1.0, 0.5, 0.25]);
    for (name, bytes) in [("exr", exr_bytes(&img)), ("hdr", hdr_bytes(&img))] {
        let back = decode(&bytes, None).unwrap();
        assert_eq!((back.width, back.height), (128, 64), "{name}");
        let s = project(&back, &EnvSettings { window: WindowSpec::None, ..EnvSettings::default() }).unwrap();
        // L_00 = 2 sqrt(pi) x radiance; the pixel quadrature adds
        // (pi / 2H) / sin(pi / 2H) - 1 = 1.0e-4 at H = 64; RGBE rounds to 2^-8.
        for (c, want) in [1.0, 0.5, 0.25].into_iter().enumerate() {
            let l00 = s.coeffs[c][0] / (2.0 * std::f64::consts::PI.sqrt());
            assert!((l00 - want).abs() < 5e-3 * want, "{name} c{c}: {l00}");
            assert!(s.coeffs[c][1..].iter().all(|x| x.abs() < 2e-3 * want), "{name} c{c}: {:?}", s.coeffs[c]);
        }
    }
}

#[test]
fn rotation_moves_a_lobe_about_y() {
    // A smooth lobe towards +X; yaw +90 degrees takes it to -Z.
    let lobe = |d: DVec3, axis: DVec3| {
        let c = d.dot(axis).max(0.0).powi(2) as f32;
        [c, c, c]
    };
    let img = map(256, 128, |d| lobe(d, DVec3::X));
    let moved = map(256, 128, |d| lobe(d, DVec3::NEG_Z));
    let w = EnvSettings { bands: 4, window: WindowSpec::None, yaw_deg: 90.0 };
    let rotated = project(&img, &w).unwrap();
    let direct = project(&moved, &EnvSettings { yaw_deg: 0.0, ..w }).unwrap();
    let scale = direct.coeffs[0].iter().map(|x| x * x).sum::<f64>().sqrt();
    for i in 0..16 {
        // Both are exact rotations of projections with the same pixel error.
        assert!((rotated.coeffs[0][i] - direct.coeffs[0][i]).abs() < 2e-3 * scale, "coefficient {i}");
    }
    // And the wrong sense would be far off.
    let wrong = project(&img, &EnvSettings { yaw_deg: -90.0, ..w }).unwrap();
    let diff: f64 = (0..16).map(|i| (wrong.coeffs[0][i] - direct.coeffs[0][i]).powi(2)).sum::<f64>().sqrt();
    assert!(diff > 0.5 * scale);
}

#[test]
fn the_window_tames_a_sun() {
    // A small bright disc (a sun) over a dark sky: without a window the
    // 4-band reconstruction goes clearly negative; sinc^4 brings it close to 0
    // (PHYSICS.md: -0.056 of the maximum for a delta sun).
    let sun = DVec3::new(0.3, 0.8, 0.5).normalize();
    let img = map(512, 256, |d| if d.dot(sun) > 0.995 { [1000.0; 3] } else { [0.0; 3] });
    let raw = project(&img, &EnvSettings { window: WindowSpec::None, ..EnvSettings::default() }).unwrap();
    let win = project(&img, &EnvSettings::default()).unwrap();
    eprintln!("min/max: none {:.4}, sinc4 {:.4}", raw.min_over_max[0], win.min_over_max[0]);
    assert!(raw.min_over_max[0] < -0.2, "{}", raw.min_over_max[0]);
    assert!(win.min_over_max[0] > -0.07 && win.min_over_max[0] < 0.0, "{}", win.min_over_max[0]);
}

#[test]
fn bad_files_are_refused() {
    assert!(matches!(decode(b"not an image", None), Err(EnvError::Decode(_))));
    let img = map(16, 8, |_| [1.0; 3]);
    let exr = exr_bytes(&img);
    assert!(matches!(decode(&exr[..exr.len() / 2], Some(EnvFormat::Exr)), Err(EnvError::Decode(_))));
    let hdr = hdr_bytes(&img);
    assert!(matches!(decode(&hdr[..hdr.len() - 20], Some(EnvFormat::Hdr)), Err(EnvError::Decode(_))));
    // A NaN and a negative radiance name their pixel.
    let mut bad = img.clone();
    bad.data[3 * 16 + 5] = [f32::NAN, 0.0, 0.0];
    match decode(&exr_bytes(&bad), None) {
        Err(EnvError::Value { x: 5, y: 3, channel: 0, .. }) => {}
        other => panic!("{other:?}"),
    }
    bad.data[3 * 16 + 5] = [1.0, -1.0, 0.0];
    assert!(matches!(decode(&exr_bytes(&bad), None), Err(EnvError::Value { channel: 1, .. })));
    // Parameters.
    assert!(matches!(project(&img, &EnvSettings { bands: 0, ..EnvSettings::default() }), Err(EnvError::Parameter(_))));
    assert!(matches!(
        project(&img, &EnvSettings { yaw_deg: f64::NAN, ..EnvSettings::default() }),
        Err(EnvError::Parameter(_))
    ));
}
