//! Every route the router has is in `api/openapi.json`, and every operation
//! there is a route (both from `srtf::service::api::routes`, the list the
//! router is built from).

use std::collections::BTreeSet;

#[test]
fn openapi_and_router_have_the_same_routes() {
    let doc: serde_json::Value = serde_json::from_str(srtf::service::api::OPENAPI).expect("api/openapi.json parses");
    assert_eq!(doc["openapi"], "3.1.0");
    let methods = ["get", "put", "post", "delete", "patch", "head", "options", "trace"];
    let mut spec = BTreeSet::new();
    for (path, item) in doc["paths"].as_object().expect("paths") {
        for (m, op) in item.as_object().unwrap() {
            if methods.contains(&m.as_str()) {
                assert!(op["responses"].is_object(), "{m} {path} has responses");
                assert!(op["operationId"].is_string(), "{m} {path} has an operationId");
                spec.insert((m.to_uppercase(), path.clone()));
            }
        }
    }
    let router: BTreeSet<(String, String)> =
        srtf::service::api::routes().into_iter().map(|(m, p, _)| (m.as_str().to_string(), p.to_string())).collect();
    let missing: Vec<_> = router.difference(&spec).collect();
    let extra: Vec<_> = spec.difference(&router).collect();
    assert!(missing.is_empty(), "routes not in api/openapi.json: {missing:?}");
    assert!(extra.is_empty(), "operations in api/openapi.json with no route: {extra:?}");
    // Every path parameter in a template is declared.
    for (path, item) in doc["paths"].as_object().unwrap() {
        for name in path.split('/').filter_map(|s| s.strip_prefix('{').and_then(|s| s.strip_suffix('}'))) {
            for (m, op) in item.as_object().unwrap() {
                let declared = op["parameters"].as_array().into_iter().flatten().any(|p| {
                    let p = match p.get("$ref").and_then(|r| r.as_str()) {
                        Some(r) => &doc["components"]["parameters"][r.rsplit('/').next().unwrap()],
                        None => p,
                    };
                    p["in"] == "path" && p["name"] == name
                });
                assert!(declared, "{m} {path} declares its path parameter {name}");
            }
        }
    }
    // Every $ref resolves.
    fn refs(v: &serde_json::Value, out: &mut Vec<String>) {
        match v {
            serde_json::Value::Object(m) => {
                if let Some(r) = m.get("$ref").and_then(|r| r.as_str()) {
                    out.push(r.to_string());
                }
                m.values().for_each(|x| refs(x, out));
            }
            serde_json::Value::Array(a) => a.iter().for_each(|x| refs(x, out)),
            _ => {}
        }
    }
    let mut rs = Vec::new();
    refs(&doc, &mut rs);
    for r in rs {
        let ptr = r.strip_prefix('#').expect("local refs only");
        assert!(doc.pointer(ptr).is_some(), "unresolved $ref {r}");
    }
}
