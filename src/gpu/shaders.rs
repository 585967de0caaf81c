//! The WGSL sources under `shaders/`, compiled into the binary, and the one
//! preprocessing step they get: `#import`.
//!
//! Each entry-point file is named for its pass; definitions shared between
//! passes (structs mirrored by `#[repr(C)]` Rust types, common functions)
//! live in `shaders/shared/`. A line of the form
//!
//! ```text
//! #import shared/test_pattern.wgsl
//! ```
//!
//! (the `#` in the first column) is replaced by that file's composed source;
//! each file is included at most once per composed module, so two imports of
//! the same shared file do not define its items twice, and a cycle is an
//! error. Nothing else is rewritten, so naga's line numbers in a composed
//! module are those of the files laid end to end.
//!
//! A new `.wgsl` file must be added to [`FILES`]; the `shaders_validate` test
//! fails on any file under `shaders/` that is missing there, and validates the
//! composed source of every file with naga (no GPU needed). Files listed in
//! [`COUNTED_LOOPS`] are compiled without naga's loop bounding
//! ([`module_counted_loops`]) and the same test holds their loops to the
//! counted form.

/// Every WGSL file, as (path relative to `shaders/`, source text).
pub const FILES: &[(&str, &str)] = &[
    ("shared/render.wgsl", include_str!("../../shaders/shared/render.wgsl")),
    ("shared/test_pattern.wgsl", include_str!("../../shaders/shared/test_pattern.wgsl")),
    ("render/compact.wgsl", include_str!("../../shaders/render/compact.wgsl")),
    ("render/raster.wgsl", include_str!("../../shaders/render/raster.wgsl")),
    ("render/resolve.wgsl", include_str!("../../shaders/render/resolve.wgsl")),
    ("render/vertex.wgsl", include_str!("../../shaders/render/vertex.wgsl")),
    ("test_gradient.wgsl", include_str!("../../shaders/test_gradient.wgsl")),
    ("test_gradient_compute.wgsl", include_str!("../../shaders/test_gradient_compute.wgsl")),
];

/// The directive that includes another file.
const IMPORT: &str = "#import ";

/// Errors composing a shader's source.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum ShaderError {
    /// The named file is not in [`FILES`].
    #[error("shader {name:?} is not one of the files under shaders/ (listed in srtf::gpu::shaders::FILES)")]
    Unknown {
        /// The requested or imported path.
        name: String,
    },
    /// A file imports itself, directly or through others.
    #[error("shader import cycle: {chain}")]
    Cycle {
        /// The chain of imports, `a -> b -> a`.
        chain: String,
    },
    /// [`module_counted_loops`] asked for a file not in [`COUNTED_LOOPS`].
    #[error("shader {name:?} is not one of srtf::gpu::shaders::COUNTED_LOOPS: its loops keep naga's bounding")]
    Uncounted {
        /// The requested path.
        name: String,
    },
}

/// The raw source of one file (imports not expanded).
pub fn raw(name: &str) -> Result<&'static str, ShaderError> {
    FILES.iter().find(|(n, _)| *n == name).map(|(_, s)| *s).ok_or_else(|| ShaderError::Unknown { name: name.into() })
}

/// The source of `name` with its imports expanded from [`FILES`]: what is
/// handed to naga and to `wgpu::Device::create_shader_module` (through
/// [`module`], or [`module_counted_loops`]).
pub fn compose(name: &str) -> Result<String, ShaderError> {
    compose_with(name, &|n| raw(n).ok().map(str::to_owned))
}

/// [`compose`] with sources from `lookup` (for example files read from disk),
/// which returns `None` for an unknown name.
pub fn compose_with(name: &str, lookup: &dyn Fn(&str) -> Option<String>) -> Result<String, ShaderError> {
    let mut out = String::new();
    let mut included = Vec::new();
    let mut stack = Vec::new();
    expand(name, lookup, &mut included, &mut stack, &mut out)?;
    Ok(out)
}

fn expand(
    name: &str,
    lookup: &dyn Fn(&str) -> Option<String>,
    included: &mut Vec<String>,
    stack: &mut Vec<String>,
    out: &mut String,
) -> Result<(), ShaderError> {
    if stack.iter().any(|s| s == name) {
        let mut chain = stack.join(" -> ");
        chain.push_str(" -> ");
        chain.push_str(name);
        return Err(ShaderError::Cycle { chain });
    }
    if included.iter().any(|s| s == name) {
        return Ok(());
    }
    let source = lookup(name).ok_or_else(|| ShaderError::Unknown { name: name.into() })?;
    stack.push(name.to_owned());
    for line in source.lines() {
        match line.strip_prefix(IMPORT) {
            Some(import) => expand(import.trim(), lookup, included, stack, out)?,
            None => {
                out.push_str(line);
                out.push('\n');
            }
        }
    }
    stack.pop();
    included.push(name.to_owned());
    Ok(())
}

/// A `wgpu` shader module from the composed source of `name`.
pub fn module(device: &wgpu::Device, name: &str) -> Result<wgpu::ShaderModule, ShaderError> {
    let source = compose(name)?;
    Ok(device.create_shader_module(wgpu::ShaderModuleDescriptor {
        label: Some(name),
        source: wgpu::ShaderSource::Wgsl(source.into()),
    }))
}

/// The files whose every loop (their imports' included) is counted: `for
/// (var i = START; i < BOUND; i++)` with `BOUND` built from literals and
/// `const` or `override` names, and nothing else writing `i`; no `loop` or
/// `while`. The `shaders_validate` test checks their composed source;
/// [`module_counted_loops`] compiles them without naga's loop bounding. A
/// loop added to such a file must keep that form.
pub const COUNTED_LOOPS: &[&str] = &["render/resolve.wgsl"];

/// [`module`] without naga's loop bounding, for a file of
/// [`COUNTED_LOOPS`]. The bounding guards against a loop that never ends
/// (a driver may then assume it unreachable); it adds a second counter and
/// exit to every loop, which kept llvmpipe from unrolling the shading pass's
/// loops over view taps and lights, whose bounds are override constants:
/// shadowed local frames took about 8 ms more CPU with it, an eighth of
/// a frame (BENCHMARKS.md, "Session 16"). A counted loop ends by
/// construction; every other runtime check (bounds, integer division)
/// stays.
pub fn module_counted_loops(device: &wgpu::Device, name: &str) -> Result<wgpu::ShaderModule, ShaderError> {
    if !COUNTED_LOOPS.contains(&name) {
        return Err(ShaderError::Uncounted { name: name.to_owned() });
    }
    let source = compose(name)?;
    let mut checks = wgpu::ShaderRuntimeChecks::checked();
    checks.force_loop_bounding = false;
    let desc = wgpu::ShaderModuleDescriptor { label: Some(name), source: wgpu::ShaderSource::Wgsl(source.into()) };
    // SAFETY: the one check turned off is the loop bounding. In a
    // COUNTED_LOOPS file each loop's counter rises by one an iteration,
    // nothing else writes it, and `i < BOUND` (BOUND fixed per pipeline)
    // turns false within 2^32 iterations, so every loop ends. That form is
    // enforced by the `shaders_validate` test, not here.
    #[allow(unsafe_code)]
    let module = unsafe { device.create_shader_module_trusted(desc, checks) };
    Ok(module)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn files(name: &str) -> Option<String> {
        let text = match name {
            "a.wgsl" => "#import shared/s.wgsl\n#import shared/s.wgsl\nfn a() {}",
            "shared/s.wgsl" => "fn s() {}",
            "loop.wgsl" => "#import shared/loop2.wgsl",
            "shared/loop2.wgsl" => "#import loop.wgsl",
            "missing.wgsl" => "#import nowhere.wgsl",
            _ => return None,
        };
        Some(text.into())
    }

    #[test]
    fn imports_expand_once_in_place() {
        assert_eq!(compose_with("a.wgsl", &files).unwrap(), "fn s() {}\nfn a() {}\n");
    }

    #[test]
    fn cycles_and_unknown_files_are_errors() {
        let err = compose_with("loop.wgsl", &files).unwrap_err();
        assert_eq!(err, ShaderError::Cycle { chain: "loop.wgsl -> shared/loop2.wgsl -> loop.wgsl".into() });
        let err = compose_with("missing.wgsl", &files).unwrap_err();
        assert_eq!(err, ShaderError::Unknown { name: "nowhere.wgsl".into() });
    }

    #[test]
    fn every_listed_file_composes() {
        for (name, _) in FILES {
            compose(name).unwrap();
        }
    }
}
