//! The scene document as rendering needs it (issue 4): every example loads,
//! each new rule rejects a bad value naming its field, the default mesh
//! camera frames the object, the output tone map, and `srtf reference` on a
//! mesh scene.

use std::path::{Path, PathBuf};
use std::process::Command;

use glam::DVec3;
use serde_json::{Value, json};
use srtf::image_io::{Image, read_exr};
use srtf::reference::mesh::{MeshCamera, MeshReference};
use srtf::scene::output::{OutputFormat, expose, tone_map, write_image};
use srtf::scene::{BoundingSphere, CameraSpec, EnvironmentSpec, LightingMode, Scene};

fn examples() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("api/examples")
}

/// A small mesh scene: a skin1 sphere of radius 5 mm, lit from above.
fn sphere(width: usize, height: usize, spp: u32) -> Value {
    json!({
        "version": 1,
        "material": {"preset": {"name": "homogeneous", "material": "skin1", "g": 0.0, "dims": [4, 4, 4]}},
        "core": {"measured": "skin1", "g": 0.0},
        "object": {"type": "builtin", "shape": "sphere", "radius_mm": 5.0, "rings": 8, "segments": 16},
        "lights": [{"type": "directional", "direction": [0.3, 1.0, 0.5], "irradiance": [1, 1, 1]}],
        "camera": {"type": "orthographic", "direction": [0, 0, 1]},
        "image": {"width": width, "height": height},
        "render": {"spp": spp, "seed": 1}
    })
}

fn slab() -> Value {
    json!({
        "version": 1,
        "material": {"preset": {"name": "jade", "seed": 1}},
        "core": {"measured": "marble"},
        "object": {"type": "slab"},
        "lights": [{"type": "directional", "direction": [0, 1, 0], "irradiance": [1, 1, 1]}],
        "camera": {"type": "orthographic", "direction": [0, 1, 1]}
    })
}

fn error_of(v: &Value) -> String {
    match Scene::from_json(&v.to_string()) {
        Ok(_) => panic!("accepted {v}"),
        Err(e) => e.to_string(),
    }
}

/// Whether two JSON values are equal, numbers within a relative 1e-12
/// (serde_json's float parsing may differ from the printed value by an ulp).
fn approx_eq(a: &Value, b: &Value) -> bool {
    match (a, b) {
        (Value::Number(x), Value::Number(y)) => {
            let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
            (x - y).abs() <= 1e-12 * x.abs().max(y.abs())
        }
        (Value::Array(x), Value::Array(y)) => x.len() == y.len() && x.iter().zip(y).all(|(x, y)| approx_eq(x, y)),
        (Value::Object(x), Value::Object(y)) => {
            x.len() == y.len() && x.iter().all(|(k, v)| y.get(k).is_some_and(|w| approx_eq(v, w)))
        }
        _ => a == b,
    }
}

#[test]
fn every_example_loads() {
    let mut names = Vec::new();
    for entry in std::fs::read_dir(examples()).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().and_then(|e| e.to_str()) != Some("json") {
            continue;
        }
        let scene = Scene::load(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        // Written back, it reads back the same.
        let written = serde_json::to_value(&scene).unwrap();
        let back = Scene::from_json(&written.to_string()).unwrap();
        assert!(approx_eq(&serde_json::to_value(&back).unwrap(), &written), "{}", path.display());
        names.push(path.file_name().unwrap().to_string_lossy().into_owned());
    }
    for want in
        ["torus_jade_local.json", "shape_environment.json", "sphere_skin_homogeneous.json", "jade_marble_sun.json"]
    {
        assert!(names.iter().any(|n| n == want), "{want} missing from {names:?}");
    }
    // The environment example's map, relative to the document, decodes.
    let env = Scene::load(&examples().join("shape_environment.json")).unwrap();
    assert_eq!(env.mode, LightingMode::Environment);
    let map = env.load_environment().unwrap().unwrap();
    assert_eq!((map.map.width, map.map.height), (64, 32));
    let mean = map.mean_radiance().unwrap();
    assert!(mean.iter().all(|&m| m > 0.1 && m < 10.0), "{mean:?}");
}

#[test]
fn each_new_rule_names_its_field() {
    type Edit = fn(&mut Value);
    let mesh_cases: Vec<(Edit, &str)> = vec![
        (|v| v["material"] = json!({"asset": ""}), "material.asset: must not be empty"),
        (|v| v["object"] = json!({"type": "mesh", "file": ""}), "object.file: must not be empty"),
        (
            |v| v["object"] = json!({"type": "mesh", "file": "a.obj", "scale": 0}),
            "object.scale: must be finite and > 0",
        ),
        (|v| v["object"] = json!({"type": "asset", "file": ""}), "object.file: must not be empty"),
        (|v| v["object"]["radius_mm"] = json!(-1), "object.radius_mm: must be finite and > 0"),
        (|v| v["object"] = json!({"type": "builtin", "shape": "torus", "minor_mm": 25}), "object.minor_mm"),
        (|v| v["object"]["shape"] = json!("cube"), "object: unknown variant `cube`"),
        (|v| v["object"]["colour"] = json!(1), "object: unknown field `colour`"),
        (|v| v["camera"]["up"] = json!([0, 0, -2]), "camera.up: must not be parallel to the view direction"),
        (|v| v["camera"]["up"] = json!([0, 0, 0]), "camera.up: must be non-zero and finite"),
        (|v| v["camera"]["view_height"] = json!(0), "camera.view_height: must be finite and > 0"),
        (
            |v| {
                v["camera"] =
                    json!({"type": "perspective", "position": [0, 0, 50], "look_at": [0, 0, 0], "fov_y_deg": 0})
            },
            "camera.fov_y_deg: must be within (0, 180)",
        ),
        (
            |v| {
                v["camera"] =
                    json!({"type": "perspective", "position": [0, 0, 50], "look_at": [0, 0, 0], "fov_y_deg": 180})
            },
            "camera.fov_y_deg: must be within (0, 180)",
        ),
        (
            |v| v["camera"] = json!({"type": "perspective", "position": [1, 2, 3], "look_at": [1, 2, 3]}),
            "camera.look_at: must differ from camera.position",
        ),
        (
            |v| v["camera"] = json!({"type": "perspective", "position": [0, 50, 0], "look_at": [0, 0, 0]}),
            "camera.up: must not be parallel to the view direction",
        ),
        (|v| v["mode"] = json!("environment"), "environment: is required in environment mode"),
        (|v| v["mode"] = json!("sunny"), "mode: unknown variant `sunny`"),
        (|v| v["environment"] = json!({"file": ""}), "environment.file: must not be empty"),
        (|v| v["environment"] = json!({"file": "a.exr", "scale": -1}), "environment.scale: must be finite and >= 0"),
        (
            |v| v["environment"] = json!({"file": "a.exr", "window": {"type": "laplacian", "lambda": -1}}),
            "environment.window.lambda: must be finite and >= 0",
        ),
        (|v| v["environment"] = json!({"file": "a.exr", "window": {"type": "sinc4", "x": 1}}), "environment: "),
        (|v| v["environment"] = json!({"file": "a.exr", "format": "png"}), "environment: unknown variant `png`"),
        (|v| v.as_object_mut().unwrap().remove("image").map(drop).unwrap(), "image: is required for mesh objects"),
        (|v| v["image"]["exposure"] = json!(31), "image.exposure: must be finite, within -30..=30"),
        (|v| v["gpu"] = json!({"shadow_map": 0}), "gpu.shadow_map: must be within 1..=8192"),
        (|v| v["gpu"] = json!({"shadows": 1}), "gpu: invalid type"),
        (|v| v["lights"] = json!([]), "lights: must name at least one light (in local mode)"),
        (
            |v| {
                v["core"] = json!("absorber");
                v["lights"] = json!([{"type": "diffuse_below", "radiance": [1, 1, 1]}]);
            },
            "lights[0]: diffuse_below is for the slab object only",
        ),
    ];
    for (edit, want) in mesh_cases {
        let mut v = sphere(8, 8, 4);
        edit(&mut v);
        let e = error_of(&v);
        assert!(e.contains(want), "wanted {want:?} in {e:?}");
    }
    // The slab keeps its rules: a plain orthographic camera above the plane.
    let slab_cases: Vec<(Edit, &str)> = vec![
        (
            |v| {
                v["camera"] =
                    json!({"type": "perspective", "position": [0, 5, 0], "look_at": [0, 0, 0], "up": [0, 0, -1]})
            },
            "camera: must be orthographic for the slab object",
        ),
        (|v| v["camera"]["centre"] = json!([0, 0, 0]), "camera.centre: only for mesh objects"),
        (|v| v["camera"]["direction"] = json!([0, -1, 0]), "camera.direction: must point above the plane"),
        (|v| v["lights"] = json!([]), "lights: must name at least one light"),
    ];
    for (edit, want) in slab_cases {
        let mut v = slab();
        edit(&mut v);
        let e = error_of(&v);
        assert!(e.contains(want), "wanted {want:?} in {e:?}");
    }
    // Environment mode needs no lights; a mesh's camera may look straight down.
    let mut v = sphere(8, 8, 4);
    v["mode"] = json!("environment");
    v["environment"] = json!({"file": "sky.hdr"});
    v["lights"] = json!([]);
    v["camera"]["direction"] = json!([0, -1, 0]);
    Scene::from_json(&v.to_string()).unwrap();

    // Values JSON cannot spell (non-finite), set in code and re-validated.
    let base = Scene::from_json(&sphere(8, 8, 4).to_string()).unwrap();
    type CodeEdit = fn(&mut Scene);
    let code_cases: Vec<(CodeEdit, &str)> = vec![
        (
            |s| {
                s.camera = CameraSpec::Perspective {
                    position: [f64::NAN, 0.0, 9.0],
                    look_at: [0.0; 3],
                    up: [0.0, 1.0, 0.0],
                    fov_y_deg: 40.0,
                }
            },
            "camera.position: must be finite",
        ),
        (
            |s| {
                s.camera = CameraSpec::Perspective {
                    position: [0.0, 0.0, 9.0],
                    look_at: [f64::INFINITY, 0.0, 0.0],
                    up: [0.0, 1.0, 0.0],
                    fov_y_deg: 40.0,
                }
            },
            "camera.look_at: must be finite",
        ),
        (
            |s| {
                s.camera = CameraSpec::Orthographic {
                    direction: [0.0, 0.0, 1.0],
                    centre: Some([0.0, f64::NAN, 0.0]),
                    up: None,
                    view_height: None,
                }
            },
            "camera.centre: must be finite",
        ),
        (
            |s| {
                s.camera = CameraSpec::Orthographic {
                    direction: [0.0, 0.0, 1.0],
                    centre: None,
                    up: None,
                    view_height: Some(f64::INFINITY),
                }
            },
            "camera.view_height: must be finite and > 0",
        ),
        (|s| s.image.as_mut().unwrap().exposure = f32::NAN, "image.exposure: must be finite"),
        (
            |s| {
                s.environment = Some(EnvironmentSpec { yaw_deg: f64::NAN, ..env_spec() });
            },
            "environment.yaw_deg: must be finite",
        ),
        (|s| s.environment = Some(EnvironmentSpec { scale: f64::INFINITY, ..env_spec() }), "environment.scale"),
    ];
    for (edit, want) in code_cases {
        let mut s = base.clone();
        edit(&mut s);
        let e = s.validate().unwrap_err().to_string();
        assert!(e.contains(want), "wanted {want:?} in {e:?}");
    }
}

fn env_spec() -> EnvironmentSpec {
    serde_json::from_value(json!({"file": "sky.hdr"})).unwrap()
}

/// Distance from `c` to the line `o + t d` (unit `d`).
fn distance_to_ray(c: DVec3, (o, d): (DVec3, DVec3)) -> f64 {
    let p = c - o;
    (p - d * p.dot(d)).length()
}

#[test]
fn default_orthographic_camera_frames_the_bounding_sphere() {
    let scene = Scene::from_json(&sphere(32, 32, 4).to_string()).unwrap();
    let mesh = scene.mesh().unwrap().expect("a mesh object");
    let bounds = BoundingSphere::of_mesh(&mesh).unwrap();
    // The sphere's box: centre near the origin, radius its half diagonal (5 sqrt 3).
    assert!(bounds.centre.length() < 1e-4 && (bounds.radius - 5.0 * 3f64.sqrt()).abs() < 1e-3, "{bounds:?}");
    let cam = scene.mesh_camera(&bounds);
    let MeshCamera::Orthographic { centre, towards_camera, up, view_height } = cam else { panic!("{cam:?}") };
    assert_eq!((centre, towards_camera, up), (bounds.centre, DVec3::Z, DVec3::Y));
    assert!((view_height - 2.2 * bounds.radius).abs() < 1e-12);

    let core = scene.core_medium().unwrap().unwrap();
    let reference = MeshReference::from_mesh(&mesh, &core, &[], None).unwrap();
    for (w, h) in [(32usize, 32usize), (48, 32), (32, 48)] {
        let scene = Scene::from_json(&sphere(w, h, 4).to_string()).unwrap();
        let cam = scene.mesh_camera(&bounds);
        let rays = reference.camera_rays(&cam, w as f64 / h as f64).unwrap();
        let pixel = |col: usize, row: usize| {
            rays.ray(2.0 * (col as f64 + 0.5) / w as f64 - 1.0, 1.0 - 2.0 * (row as f64 + 0.5) / h as f64)
        };
        // Corners, and the middles of the edges (which a view of 2 radii would cut).
        let (cx, cy) = (w / 2, h / 2);
        for (col, row) in [(0, 0), (w - 1, 0), (0, h - 1), (w - 1, h - 1), (0, cy), (w - 1, cy), (cx, 0), (cx, h - 1)] {
            let d = distance_to_ray(bounds.centre, pixel(col, row));
            assert!(d > bounds.radius, "{w}x{h}: pixel ({col}, {row}) passes {d} from the centre");
        }
        // The image centre's ray goes through the centre; image up is world +Y.
        let d = distance_to_ray(bounds.centre, rays.ray(0.0, 0.0));
        assert!(d < 1e-9, "centre ray misses by {d}");
        let (o, _) = pixel(cx, 0);
        assert!(o.y > bounds.radius, "row 0 is at the top: {o}");
    }
    // A view straight down takes the slab's image up, world -Z.
    let mut down = scene.clone();
    down.camera = CameraSpec::Orthographic { direction: [0.0, 1.0, 0.0], centre: None, up: None, view_height: None };
    down.validate().unwrap();
    assert!(matches!(down.mesh_camera(&bounds), MeshCamera::Orthographic { up, .. } if up == DVec3::NEG_Z));
}

#[test]
fn output_tone_map() {
    // PNG: linear x 2^exposure, clamp, sRGB, 8 bits.
    assert_eq!(tone_map(0.5, 0.0), 188);
    assert_eq!(tone_map(0.25, 1.0), 188, "exposure +1 doubles");
    assert_eq!(tone_map(0.6, 1.0), 255, "doubled before the clamp");
    assert!(tone_map(0.6, 0.0) < 255);
    assert_eq!((tone_map(0.0, 5.0), tone_map(1.0, 0.0), tone_map(2.0, -1.0)), (0, 255, 255));
    // EXR: linear x 2^exposure, floats.
    let img = Image { width: 2, height: 1, data: vec![[0.5, 0.25, 3.0], [0.0, 1.0, 0.6]] };
    assert_eq!(expose(&img, 1.0).data, vec![[1.0, 0.5, 6.0], [0.0, 2.0, 1.2]]);
    let dir = tempfile::tempdir().unwrap();
    let (exr, png) = (dir.path().join("a.exr"), dir.path().join("a.png"));
    assert_eq!(OutputFormat::from_path(&exr), Some(OutputFormat::Exr));
    assert_eq!(OutputFormat::from_path(Path::new("A.PNG")), Some(OutputFormat::Png));
    assert_eq!(OutputFormat::from_path(Path::new("a.jpg")), None);
    write_image(&exr, OutputFormat::Exr, &img, -1.0).unwrap();
    assert_eq!(read_exr(&exr).unwrap(), expose(&img, -1.0));
    write_image(&png, OutputFormat::Png, &img, 1.0).unwrap();
    let back = image::open(&png).unwrap().to_rgb8();
    assert_eq!(back.get_pixel(0, 0).0, [255, tone_map(0.25, 1.0), 255]);
    assert_eq!(back.get_pixel(1, 0).0, [0, 255, 255]);
    assert!(write_image(&png, OutputFormat::Png, &img, f32::NAN).is_err());
}

#[test]
fn mesh_reference_warns_what_it_leaves_out() {
    // A homogeneous shell of the core's medium: nothing left out.
    let scene = Scene::from_json(&sphere(8, 8, 4).to_string()).unwrap();
    let setup = scene.mesh_reference().unwrap();
    assert!(setup.warnings.is_empty(), "{:?}", setup.warnings);
    assert_eq!((setup.width, setup.height), (8, 8));
    // A heterogeneous shell still renders, with a warning.
    let mut v = sphere(8, 8, 4);
    v["material"] = json!({"preset": {"name": "jade", "seed": 1, "dims": [8, 8, 4]}});
    let setup = Scene::from_json(&v.to_string()).unwrap().mesh_reference().unwrap();
    assert!(setup.warnings.iter().any(|w| w.contains("heterogeneous")), "{:?}", setup.warnings);
    // Environment mode: the map's mean as a uniform environment, with a warning.
    let mut v = sphere(8, 8, 4);
    v["mode"] = json!("environment");
    v["environment"] = json!({"file": examples().join("sky.hdr")});
    let setup = Scene::from_json(&v.to_string()).unwrap().mesh_reference().unwrap();
    assert!(setup.warnings.iter().any(|w| w.contains("uniform")), "{:?}", setup.warnings);
    // What the mesh reference cannot do is an error naming the field.
    let mut v = sphere(8, 8, 4);
    v["core"] = json!("absorber");
    let e = Scene::from_json(&v.to_string()).unwrap().mesh_reference().unwrap_err().to_string();
    assert!(e.starts_with("core: "), "{e}");
    let mut v = sphere(8, 8, 4);
    v["object"] = json!({"type": "builtin", "shape": "slab", "size_mm": 5, "cells": 2});
    let e = Scene::from_json(&v.to_string()).unwrap().mesh_reference().unwrap_err().to_string();
    assert!(e.starts_with("object: ") && e.contains("closed"), "{e}");
}

#[test]
fn srtf_reference_renders_a_mesh_scene() {
    let dir = tempfile::tempdir().unwrap();
    let scene = dir.path().join("sphere.json");
    std::fs::write(&scene, sphere(32, 32, 4).to_string()).unwrap();
    let out = dir.path().join("sphere.png");
    let run = Command::new(env!("CARGO_BIN_EXE_srtf"))
        .args(["reference", "--scene"])
        .arg(&scene)
        .arg("-o")
        .arg(&out)
        .args(["--threads", "2"])
        .output()
        .unwrap();
    let log = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "srtf reference failed: {log}");
    assert!(!log.contains("not in this reference"), "a homogeneous sphere needs no warning: {log}");
    let mean = read_exr(&dir.path().join("sphere.exr")).unwrap();
    let stderr = read_exr(&dir.path().join("sphere.stderr.exr")).unwrap();
    assert_eq!((mean.width, mean.height, stderr.width), (32, 32, 32));
    // The view is 2.2 bounding-sphere radii (of the 5 mm sphere's box) high:
    // the sphere covers pixels within 32 / (2.2 sqrt 3) = 8.4 px of the centre.
    let radius_px = 32.0 / (2.2 * 3f64.sqrt());
    let (mut lit, mut inside) = (0, 0);
    for row in 0..32 {
        for col in 0..32 {
            let r = ((col as f64 + 0.5 - 16.0).powi(2) + (row as f64 + 0.5 - 16.0).powi(2)).sqrt();
            let p = mean.get(col, row);
            if r > radius_px + 1.5 {
                assert_eq!(p, [0.0; 3], "background ({col}, {row}) must be black");
                assert_eq!(stderr.get(col, row), [0.0; 3]);
            } else if r < radius_px - 1.5 {
                inside += 1;
                lit += p.iter().all(|&x| x > 0.0 && x.is_finite()) as usize;
            }
        }
    }
    assert!(inside > 100 && lit == inside, "{lit} of {inside} pixels inside the sphere are lit");
    let png = image::open(&out).unwrap().to_rgb8();
    assert_eq!(png.dimensions(), (32, 32));
    assert_eq!(png.get_pixel(16, 16).0, mean.get(16, 16).map(|v| tone_map(v, 0.0)));
    assert_eq!(png.get_pixel(0, 0).0, [0, 0, 0]);
}
