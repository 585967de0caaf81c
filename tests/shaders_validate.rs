//! Every WGSL file under `shaders/` is parsed and validated by naga, with
//! its `#import`s expanded, on the CPU: no GPU needed.

use std::path::{Path, PathBuf};

use srtf::gpu::shaders;

fn shader_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("shaders")
}

/// Paths of every `.wgsl` file under `dir`, relative to it, with `/` separators.
fn wgsl_files(dir: &Path, prefix: &str, out: &mut Vec<String>) {
    let mut entries: Vec<_> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).collect();
    entries.sort();
    for path in entries {
        let name = path.file_name().unwrap().to_str().unwrap().to_owned();
        if path.is_dir() {
            wgsl_files(&path, &format!("{prefix}{name}/"), out);
        } else if name.ends_with(".wgsl") {
            out.push(format!("{prefix}{name}"));
        }
    }
}

/// naga's verdict on one composed source: `Err` with its diagnostics.
fn validate(name: &str, source: &str) -> Result<(), String> {
    let module = naga::front::wgsl::parse_str(source).map_err(|e| e.emit_to_string_with_path(source, name))?;
    let mut validator =
        naga::valid::Validator::new(naga::valid::ValidationFlags::all(), naga::valid::Capabilities::all());
    validator.validate(&module).map_err(|e| e.emit_to_string_with_path(source, name))?;
    Ok(())
}

#[test]
fn every_wgsl_file_is_valid() {
    let dir = shader_dir();
    let mut files = Vec::new();
    wgsl_files(&dir, "", &mut files);
    assert!(!files.is_empty(), "no .wgsl files found under {}", dir.display());
    let from_disk = |name: &str| std::fs::read_to_string(dir.join(name)).ok();
    let mut failures = Vec::new();
    for name in &files {
        if shaders::raw(name).is_err() {
            failures.push(format!("{name}: not listed in srtf::gpu::shaders::FILES"));
        }
        match shaders::compose_with(name, &from_disk) {
            Ok(source) => {
                if let Err(e) = validate(name, &source) {
                    failures.push(format!("{name}: invalid (line numbers are in the composed source):\n{e}"));
                }
            }
            Err(e) => failures.push(format!("{name}: {e}")),
        }
    }
    for (name, _) in shaders::FILES {
        if !files.iter().any(|f| f == name) {
            failures.push(format!("{name}: listed in FILES but not under shaders/"));
        }
    }
    assert!(
        failures.is_empty(),
        "{} of {} shader files failed:\n\n{}",
        failures.len(),
        files.len(),
        failures.join("\n\n")
    );
    println!("validated {} shader files: {}", files.len(), files.join(", "));
}

#[test]
fn an_invalid_shader_is_reported() {
    // The check above must be able to fail: a type error and a parse error.
    let err = validate("bad.wgsl", "fn f() -> f32 { return vec2<f32>(1.0); }").unwrap_err();
    assert!(err.contains("bad.wgsl"), "{err}");
    assert!(validate("bad.wgsl", "fn f( {").is_err());
    assert!(validate("good.wgsl", "fn f() -> f32 { return 1.0; }").is_ok());
}
