//! Tests of the scene document, its examples and its schema.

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
/// `scene.schema.json` uses (type, const, enum, properties, required,
/// additionalProperties: false, items, minItems, maxItems, minimum, maximum,
/// exclusiveMinimum, exclusiveMaximum, minLength, oneOf, $ref to `#/$defs/`).
fn check(schema: &Value, root: &Value, v: &Value, path: &str) -> Result<(), String> {
    let fail = |m: String| Err(format!("{path}: {m}"));
    if let Some(r) = schema.get("$ref").and_then(Value::as_str) {
        let name = r.strip_prefix("#/$defs/").expect("only local refs");
        check(&root["$defs"][name], root, v, path)?;
    }
    if let Some(alts) = schema.get("oneOf").and_then(Value::as_array) {
        let n = alts.iter().filter(|s| check(s, root, v, path).is_ok()).count();
        if n != 1 {
            return fail(format!("matches {n} of the oneOf alternatives"));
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
                check(items, root, x, &format!("{path}[{n}]"))?;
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
                Some(s) => check(s, root, x, &format!("{path}.{k}"))?,
                None if schema.get("additionalProperties") == Some(&Value::Bool(false)) => {
                    return fail(format!("unknown property {k}"));
                }
                None => {}
            }
        }
    }
    Ok(())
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
        check(&schema, &schema, &raw, "example").unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        // What the crate writes back validates too.
        let written = serde_json::to_value(&scene).unwrap();
        check(&schema, &schema, &written, "written").unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        assert_eq!(scene.base_dir.as_deref(), path.parent());
    }
    assert!(n >= 2, "expected example scenes in api/examples");
}

#[test]
fn schema_names_every_top_level_field() {
    let schema = schema();
    let props: Vec<&String> = schema["properties"].as_object().unwrap().keys().collect();
    let mut scene = Scene::from_json(&minimal().to_string()).unwrap();
    scene.image = Some(ImageSpec { width: 4, height: 4 });
    let written = serde_json::to_value(&scene).unwrap();
    let fields: Vec<&String> = written.as_object().unwrap().keys().collect();
    let (mut a, mut b) = (props.clone(), fields.clone());
    a.sort();
    b.sort();
    assert_eq!(a, b, "schema properties vs Scene fields");
    for r in schema["required"].as_array().unwrap() {
        assert!(
            minimal().get(r.as_str().unwrap()).is_some(),
            "{r} is required by the schema but not by the minimal document"
        );
    }
    // The schema rejects what serde rejects, in a few cases.
    let mut bad = minimal();
    bad["lights"][0]["colour"] = json!(1);
    assert!(check(&schema, &schema, &bad, "doc").is_err());
    let mut bad = minimal();
    bad["core"] = json!("glass");
    assert!(check(&schema, &schema, &bad, "doc").is_err());
    assert!(check(&schema, &schema, &minimal(), "doc").is_ok());
}

#[test]
fn loading_normalises_and_defaults() {
    let s = Scene::from_json(&minimal().to_string()).unwrap();
    assert_eq!(s.lights[0], LightSpec::Directional { direction: [0.0, 1.0, 0.0], irradiance: [1.0; 3] });
    let CameraSpec::Orthographic { direction } = s.camera;
    assert!((direction[1] - 0.5f64.sqrt()).abs() < 1e-15 && (direction[2] - 0.5f64.sqrt()).abs() < 1e-15);
    assert_eq!(s.render, RenderSpec { spp: 256, seed: 1, max_depth: None });
    assert_eq!(s.image, None);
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
