//! Tests of the scene document, its examples and its schema.

use std::collections::BTreeSet;

use super::*;
use serde_json::{Value, json};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn schema() -> Value {
    let text = std::fs::read_to_string(root().join("api/scene.schema.json")).unwrap();
    serde_json::from_str(&text).expect("the schema is valid JSON")
}

fn minimal() -> Value {
    json!({
        "version": 1,
        "material": {"preset": {"name": "jade", "seed": 1}},
        "core": {"measured": "marble", "g": 0.0},
        "object": {"type": "slab"},
        "lights": [{"type": "directional", "direction": [0, 2, 0], "irradiance": [1, 1, 1]}],
        "camera": {"type": "orthographic", "direction": [0, 1, 1]}
    })
}

fn err_of(v: &Value) -> String {
    Scene::from_json(&v.to_string()).unwrap_err().to_string()
}

/// A small validator for the subset of JSON Schema 2020-12 that
/// `scene.schema.json` uses (boolean schemas, type, const, enum, properties,
/// required, additionalProperties: false, items, minItems, maxItems, minimum,
/// maximum, exclusiveMinimum, exclusiveMaximum, minLength, oneOf, allOf,
/// if/then/else, $ref to `#/$defs/`). `ptr` is the schema location of
/// `schema`; every property met is recorded in `seen` as `ptr/properties/key`
/// (for oneOf, only the matching alternative's).
fn check(
    schema: &Value,
    root: &Value,
    v: &Value,
    path: &str,
    ptr: &str,
    seen: &mut BTreeSet<String>,
) -> Result<(), String> {
    let fail = |m: String| Err(format!("{path}: {m}"));
    match schema {
        Value::Bool(true) => return Ok(()),
        Value::Bool(false) => return fail("is not allowed here".into()),
        _ => {}
    }
    if let Some(r) = schema.get("$ref").and_then(Value::as_str) {
        let name = r.strip_prefix("#/$defs/").expect("only local refs");
        check(&root["$defs"][name], root, v, path, &format!("#/$defs/{name}"), seen)?;
    }
    if let Some(alts) = schema.get("oneOf").and_then(Value::as_array) {
        let mut matched = Vec::new();
        for (n, s) in alts.iter().enumerate() {
            let mut mine = BTreeSet::new();
            if check(s, root, v, path, &format!("{ptr}/oneOf/{n}"), &mut mine).is_ok() {
                matched.push(mine);
            }
        }
        if matched.len() != 1 {
            return fail(format!("matches {} of the oneOf alternatives", matched.len()));
        }
        seen.extend(matched.pop().unwrap());
    }
    if let Some(all) = schema.get("allOf").and_then(Value::as_array) {
        for (n, s) in all.iter().enumerate() {
            check(s, root, v, path, &format!("{ptr}/allOf/{n}"), seen)?;
        }
    }
    if let Some(cond) = schema.get("if") {
        let branch = if check(cond, root, v, path, "if", &mut BTreeSet::new()).is_ok() { "then" } else { "else" };
        if let Some(s) = schema.get(branch) {
            check(s, root, v, path, &format!("{ptr}/{branch}"), seen)?;
        }
    }
    if let Some(c) = schema.get("const")
        && c != v
    {
        return fail(format!("must be {c}"));
    }
    if let Some(e) = schema.get("enum").and_then(Value::as_array)
        && !e.contains(v)
    {
        return fail(format!("must be one of {e:?}"));
    }
    if let Some(t) = schema.get("type") {
        let types: Vec<&str> = match t {
            Value::String(s) => vec![s.as_str()],
            Value::Array(a) => a.iter().map(|x| x.as_str().unwrap()).collect(),
            _ => panic!("bad type"),
        };
        let ok = types.iter().any(|t| match *t {
            "object" => v.is_object(),
            "array" => v.is_array(),
            "string" => v.is_string(),
            "number" => v.is_number(),
            "integer" => v.is_u64() || v.is_i64(),
            "null" => v.is_null(),
            "boolean" => v.is_boolean(),
            _ => panic!("unknown type {t}"),
        });
        if !ok {
            return fail(format!("must be of type {t}"));
        }
    }
    if let Some(x) = v.as_f64() {
        let num = |k: &str| schema.get(k).and_then(Value::as_f64);
        if num("minimum").is_some_and(|m| x < m) || num("maximum").is_some_and(|m| x > m) {
            return fail("out of range".into());
        }
        if num("exclusiveMinimum").is_some_and(|m| x <= m) || num("exclusiveMaximum").is_some_and(|m| x >= m) {
            return fail("out of range".into());
        }
    }
    if let (Some(s), Some(m)) = (v.as_str(), schema.get("minLength").and_then(Value::as_u64))
        && (s.len() as u64) < m
    {
        return fail("too short".into());
    }
    if let Some(a) = v.as_array() {
        let len = a.len() as u64;
        if schema.get("minItems").and_then(Value::as_u64).is_some_and(|m| len < m)
            || schema.get("maxItems").and_then(Value::as_u64).is_some_and(|m| len > m)
        {
            return fail("wrong number of items".into());
        }
        if let Some(items) = schema.get("items") {
            for (n, x) in a.iter().enumerate() {
                check(items, root, x, &format!("{path}[{n}]"), &format!("{ptr}/items"), seen)?;
            }
        }
    }
    if let Some(o) = v.as_object() {
        let props = schema.get("properties").and_then(Value::as_object);
        if let Some(req) = schema.get("required").and_then(Value::as_array) {
            for r in req {
                if !o.contains_key(r.as_str().unwrap()) {
                    return fail(format!("missing required {r}"));
                }
            }
        }
        for (k, x) in o {
            match props.and_then(|p| p.get(k)) {
                Some(s) => {
                    check(s, root, x, &format!("{path}.{k}"), &format!("{ptr}/properties/{k}"), seen)?;
                    seen.insert(format!("{ptr}/properties/{k}"));
                }
                None if schema.get("additionalProperties") == Some(&Value::Bool(false)) => {
                    return fail(format!("unknown property {k}"));
                }
                None => {}
            }
        }
    }
    Ok(())
}

/// [`check`] from the schema's root, recording nothing.
fn validate_doc(schema: &Value, v: &Value) -> Result<(), String> {
    check(schema, schema, v, "doc", "#", &mut BTreeSet::new())
}

/// Every property the schema names, as `ptr/properties/key`, outside the
/// `if`/`then`/`else` rules (which restate properties, not define them).
fn schema_properties(schema: &Value, ptr: &str, out: &mut BTreeSet<String>) {
    match schema {
        Value::Object(o) => {
            for (k, x) in o {
                if matches!(k.as_str(), "if" | "then" | "else" | "default") {
                    continue;
                }
                let here = format!("{ptr}/{k}");
                if k == "properties" {
                    for (name, sub) in x.as_object().unwrap() {
                        out.insert(format!("{here}/{name}"));
                        schema_properties(sub, &format!("{here}/{name}"), out);
                    }
                } else {
                    schema_properties(x, &here, out);
                }
            }
        }
        Value::Array(a) => {
            for (n, x) in a.iter().enumerate() {
                schema_properties(x, &format!("{ptr}/{n}"), out);
            }
        }
        _ => {}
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
fn examples_parse_and_match_the_schema() {
    let schema = schema();
    let mut n = 0;
    for entry in std::fs::read_dir(root().join("api/examples")).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().and_then(|e| e.to_str()) != Some("json") {
            continue;
        }
        n += 1;
        let scene = Scene::load(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let raw: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        validate_doc(&schema, &raw).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        // What the crate writes back validates too, and reads back the same.
        let written = serde_json::to_value(&scene).unwrap();
        validate_doc(&schema, &written).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let back = serde_json::to_value(Scene::from_json(&written.to_string()).unwrap()).unwrap();
        assert!(approx_eq(&back, &written), "{}: {back} vs {written}", path.display());
        assert_eq!(scene.base_dir.as_deref(), path.parent());
    }
    assert!(n >= 5, "expected example scenes in api/examples");
}

/// Documents that, together, give every optional field and every variant.
fn maximal_documents() -> Vec<Value> {
    let full = json!({
        "version": 1,
        "material": {"preset": {"name": "jade", "seed": 3, "dims": [8, 8, 4], "voxel_size_mm": 0.05}},
        "core": {"measured": "marble", "g": 0.1},
        "object": {"type": "builtin", "shape": "torus", "major_mm": 20, "minor_mm": 8, "major_segments": 40,
                   "minor_segments": 16},
        "lights": [{"type": "directional", "direction": [0, 1, 1], "irradiance": [1, 1, 1]}],
        "camera": {"type": "orthographic", "direction": [0, 1, 1], "centre": [0, 0, 0], "up": [0, 1, 0],
                   "view_height": 60},
        "environment": {"file": "sky.hdr", "format": "hdr", "yaw_deg": 30, "window": {"type": "laplacian", "lambda": 0.01},
                        "scale": 2},
        "mode": "local",
        "image": {"width": 32, "height": 24, "exposure": -1},
        "render": {"spp": 16, "seed": 5, "max_depth": 8},
        "gpu": {"shadows": false, "shadow_map": 1024}
    });
    let with = |edits: &[(&str, Value)]| {
        let mut d = full.clone();
        for (k, v) in edits {
            d[*k] = v.clone();
        }
        d
    };
    vec![
        full.clone(),
        with(&[
            (
                "material",
                json!({"preset": {"name": "homogeneous", "material": "skin1", "g": 0.2, "dims": [4, 4, 4],
                                            "voxel_size_mm": 0.1}}),
            ),
            ("core", json!({"sigma_s": [1, 1, 1], "sigma_a": [0.1, 0.1, 0.1], "g": 0.3})),
            ("object", json!({"type": "builtin", "shape": "sphere", "radius_mm": 5, "rings": 8, "segments": 16})),
            (
                "camera",
                json!({"type": "perspective", "position": [0, 0, 50], "look_at": [0, 0, 0], "up": [0, 1, 0],
                              "fov_y_deg": 30}),
            ),
            (
                "environment",
                json!({"file": "sky.exr", "format": "exr", "yaw_deg": 0, "window": {"type": "none"}, "scale": 1}),
            ),
            ("mode", json!("environment")),
            ("lights", json!([])),
        ]),
        with(&[
            ("material", json!({"file": "v.vol"})),
            ("object", json!({"type": "builtin", "shape": "shape", "diameter_mm": 30, "frequency": 8, "seed": 2})),
            ("environment", json!({"file": "sky.exr", "window": {"type": "sinc4"}})),
        ]),
        with(&[
            ("material", json!({"asset": "m.srtfmat"})),
            ("object", json!({"type": "builtin", "shape": "slab", "size_mm": 10, "cells": 4})),
        ]),
        with(&[("object", json!({"type": "mesh", "file": "bunny.ply", "scale": 1000}))]),
        with(&[("object", json!({"type": "asset", "file": "t.srtfobj"}))]),
        json!({
            "version": 1,
            "material": {"preset": {"name": "skin", "seed": 1, "dims": [8, 8, 4], "voxel_size_mm": 0.05}},
            "core": "absorber",
            "object": {"type": "slab"},
            "lights": [{"type": "diffuse_below", "radiance": [1, 1, 1]},
                       {"type": "directional", "direction": [0, 1, 0], "irradiance": [1, 1, 1]}],
            "camera": {"type": "orthographic", "direction": [0, 1, 0]}
        }),
    ]
}

#[test]
fn schema_and_types_name_the_same_fields() {
    let schema = schema();
    // What the crate writes back from the maximal documents covers every
    // property the schema names (so the types know each of them), and
    // validates (so the schema allows every key the types write).
    let mut seen = BTreeSet::new();
    for doc in maximal_documents() {
        let scene = Scene::from_json(&doc.to_string()).unwrap_or_else(|e| panic!("{e}: {doc}"));
        let written = serde_json::to_value(&scene).unwrap();
        check(&schema, &schema, &written, "written", "#", &mut seen).unwrap_or_else(|e| panic!("{e}: {written}"));
        check(&schema, &schema, &doc, "doc", "#", &mut BTreeSet::new()).unwrap_or_else(|e| panic!("{e}: {doc}"));
    }
    let mut named = BTreeSet::new();
    schema_properties(&schema, "#", &mut named);
    let missing: Vec<&String> = named.difference(&seen).collect();
    assert!(missing.is_empty(), "schema properties no written document uses: {missing:?}");
    // The top level in particular.
    let top: BTreeSet<&String> = schema["properties"].as_object().unwrap().keys().collect();
    let full = serde_json::to_value(Scene::from_json(&maximal_documents()[0].to_string()).unwrap()).unwrap();
    assert_eq!(top, full.as_object().unwrap().keys().collect(), "schema properties vs Scene fields");
    for r in schema["required"].as_array().unwrap() {
        assert!(
            minimal().get(r.as_str().unwrap()).is_some(),
            "{r} is required by the schema but not by the minimal document"
        );
    }
}

#[test]
fn schema_rejects_what_loading_rejects() {
    let schema = schema();
    assert!(validate_doc(&schema, &minimal()).is_ok());
    type Edit = Box<dyn Fn(&mut Value)>;
    let mesh = || {
        let mut v = minimal();
        v["object"] = json!({"type": "builtin", "shape": "sphere"});
        v["image"] = json!({"width": 8, "height": 8});
        v
    };
    let cases: Vec<(Value, Edit)> = vec![
        (minimal(), Box::new(|v| v["lights"][0]["colour"] = json!(1))),
        (minimal(), Box::new(|v| v["core"] = json!("glass"))),
        (minimal(), Box::new(|v| v["lights"] = json!([]))),
        (minimal(), Box::new(|v| v["mode"] = json!("environment"))),
        (minimal(), Box::new(|v| v["camera"]["up"] = json!([0, 1, 0]))),
        (
            minimal(),
            Box::new(|v| v["camera"] = json!({"type": "perspective", "position": [0, 1, 0], "look_at": [0, 0, 0]})),
        ),
        (minimal(), Box::new(|v| v["image"] = json!({"width": 8, "height": 8, "exposure": 31}))),
        (minimal(), Box::new(|v| v["gpu"] = json!({"shadow_map": 0}))),
        (mesh(), Box::new(|v| v.as_object_mut().unwrap().remove("image").map(|_| ()).unwrap())),
        (mesh(), Box::new(|v| v["lights"] = json!([{"type": "diffuse_below", "radiance": [1, 1, 1]}]))),
        (mesh(), Box::new(|v| v["object"]["shape"] = json!("cube"))),
        (mesh(), Box::new(|v| v["object"]["radius_mm"] = json!(0))),
        (
            mesh(),
            Box::new(|v| {
                v["camera"] =
                    json!({"type": "perspective", "position": [0, 0, 9], "look_at": [0, 0, 0], "fov_y_deg": 180})
            }),
        ),
        (mesh(), Box::new(|v| v["environment"] = json!({"file": "a.exr", "window": {"type": "sinc4", "x": 1}}))),
    ];
    for (n, (base, edit)) in cases.into_iter().enumerate() {
        assert!(validate_doc(&schema, &base).is_ok(), "case {n}: base");
        let mut bad = base;
        edit(&mut bad);
        assert!(validate_doc(&schema, &bad).is_err(), "case {n}: the schema accepts {bad}");
        assert!(Scene::from_json(&bad.to_string()).is_err(), "case {n}: loading accepts {bad}");
    }
}

#[test]
fn loading_normalises_and_defaults() {
    let s = Scene::from_json(&minimal().to_string()).unwrap();
    assert_eq!(s.lights[0], LightSpec::Directional { direction: [0.0, 1.0, 0.0], irradiance: [1.0; 3] });
    let CameraSpec::Orthographic { direction, centre: None, up: None, view_height: None } = s.camera else {
        panic!("orthographic")
    };
    assert!((direction[1] - 0.5f64.sqrt()).abs() < 1e-15 && (direction[2] - 0.5f64.sqrt()).abs() < 1e-15);
    assert_eq!(s.render, RenderSpec { spp: 256, seed: 1, max_depth: None });
    assert_eq!(s.image, None);
    assert_eq!((s.mode, s.environment.clone(), s.gpu), (LightingMode::Local, None, GpuSpec::default()));
    assert_eq!(s.exposure(), 0.0);
    assert!(s.core_medium().unwrap().is_some());
    // World <-> slab frames: volume z is world +Y, volume y is world -Z.
    assert_eq!(slab_to_world(DVec3::Z), DVec3::Y);
    assert_eq!(slab_to_world(DVec3::Y), -DVec3::Z);
    assert_eq!(world_to_slab(slab_to_world(DVec3::new(0.1, 0.2, 0.3))), DVec3::new(0.1, 0.2, 0.3));
    assert_eq!(slab_to_world(DVec3::X).cross(slab_to_world(DVec3::Y)), slab_to_world(DVec3::Z));
}

#[test]
fn errors_name_the_field() {
    type Edit = Box<dyn Fn(&mut Value)>;
    let cases: Vec<(Edit, &str)> = vec![
        (
            Box::new(|v| v["lights"][0]["direction"] = json!([0, 0, 0])),
            "lights[0].direction: must be non-zero and finite",
        ),
        (Box::new(|v| v["lights"][0]["irradiance"] = json!([1, -1, 1])), "lights[0].irradiance[1]"),
        (Box::new(|v| v["camera"]["direction"] = json!([0, -1, 0])), "camera.direction: must point above the plane"),
        (Box::new(|v| v["camera"]["direction"] = json!([1, 0, 0])), "camera.direction: must point above the plane"),
        (Box::new(|v| v["image"] = json!({"width": 0, "height": 4})), "image.width"),
        (Box::new(|v| v["image"] = json!({"width": 4, "height": 9000})), "image.height"),
        (Box::new(|v| v["render"] = json!({"spp": 1})), "render.spp"),
        (Box::new(|v| v["render"] = json!({"sp": 1})), "render: unknown field `sp`"),
        (Box::new(|v| v["version"] = json!(2)), "version"),
        (Box::new(|v| v["core"] = json!({"measured": "jelly"})), "core.measured: unknown material"),
        (Box::new(|v| v["core"] = json!({"sigma_s": [1, 1]})), "core: "),
        (Box::new(|v| v["lights"] = json!([])), "lights: must name at least one light"),
        (Box::new(|v| v["lights"][0]["type"] = json!("spot")), "lights[0]: unknown variant `spot`"),
        (
            Box::new(|v| v["lights"][0] = json!({"type": "diffuse_below", "radiance": [1, 1, 1]})),
            "core: must be \"absorber\"",
        ),
        (Box::new(|v| v["object"] = json!({"type": "slab", "tile": 2})), "object: unknown field `tile`"),
        (Box::new(|v| v["material"] = json!({"file": ""})), "material.file: must not be empty"),
        (Box::new(|v| v["extra"] = json!(0)), "document: unknown field `extra`"),
    ];
    for (edit, want) in cases {
        let mut v = minimal();
        edit(&mut v);
        let e = err_of(&v);
        assert!(e.contains(want), "wanted {want:?} in {e:?}");
    }
    assert!(Scene::from_json("{ not json").unwrap_err().to_string().starts_with("document: "));
    assert!(Scene::from_json("[1]").is_err());
    let mut two = minimal();
    two["core"] = json!("absorber");
    two["lights"] =
        json!([{"type": "diffuse_below", "radiance": [1, 1, 1]}, {"type": "diffuse_below", "radiance": [1, 1, 1]}]);
    assert!(err_of(&two).contains("lights[1]: lights[0] is already diffuse_below"));
    let mut file = minimal();
    file["material"] = json!({"file": "nowhere.vol"});
    let s = Scene::from_json(&file.to_string()).unwrap();
    let e = s.build_volume().unwrap_err();
    assert!(matches!(e, SceneError::VolumeFile(_)), "{e}");
    assert!(e.to_string().starts_with("material.file: ") && e.to_string().contains("nowhere.vol"), "{e}");
}
