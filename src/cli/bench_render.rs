//! `srtf bench render`: frame time of the resident GPU renderer, split into
//! render (record, submit, GPU work), readback and encode (PNG, EXR), for
//! local lighting (with and without shadow maps) and environment lighting,
//! and for the array formats the compression chooses against f32. Latency
//! is one frame start to end; throughput runs frames back to back with the
//! encode of frame `n` on another thread while frame `n + 1` renders (two
//! frames in flight). Every frame is also checked against the CPU twin on
//! the first frame of each variant, so a fast but wrong variant shows; with
//! shadows, the `shadow error` column is the share of shadowed pixels on
//! which the shadow map and the twin's shadow rays disagree (`--light`
//! picks a light that casts shadows in view: the default casts few).

use anyhow::{Context, Result, anyhow};
use glam::DVec3;
use srtf::compress::{Channels, Compressed, Format, Options, Quant, compress};
use srtf::envmap::{EnvSettings, SkyPatch, project, synthetic_sky};
use srtf::gpu::{Gpu, GpuOptions};
use srtf::image_io::{Image, encode_exr, encode_png};
use srtf::object::{ObjectAsset, ObjectSettings};
use srtf::reference::DirectionalLight;
use srtf::render::gpu::{Interpolation, Renderer, Skip, Taps};
use srtf::render::{FrameParams, Mode, cpu, framing_camera};
use srtf::transport::material::Tables;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

/// Arguments of `srtf bench render`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The material asset.
    #[arg(long)]
    pub material: PathBuf,
    /// An object asset made with this material (skips the object precompute);
    /// written there after the precompute when it does not exist.
    #[arg(long)]
    pub object: Option<PathBuf>,
    /// The built-in mesh when no object is given.
    #[arg(long, default_value = "shape")]
    pub builtin: String,
    /// The core when no object is given.
    #[arg(long, default_value = "marble")]
    pub core: String,
    /// Frame size, pixels.
    #[arg(long, default_value_t = 512)]
    pub size: u32,
    /// The directional light's direction (towards the light), world
    /// coordinates.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true, default_values_t = [0.5, 0.8, 0.6])]
    pub light: Vec<f64>,
    /// Frames timed per variant.
    #[arg(long, default_value_t = 20)]
    pub frames: usize,
    /// Turn the camera by this many degrees between timed frames (a served
    /// stream's frames differ; a benchmark of one repeated frame may hide costs).
    #[arg(long, default_value_t = 0.0)]
    pub orbit_deg: f64,
    /// Variants to run (comma-separated): auto (the default compression
    /// and lookups: piecewise linear), bilinear (the default compression,
    /// bilinear lookups), nearest-views, nearest-views-lights, smallest (`Quant::Smallest`:
    /// unorm8 with per-view parameters where the default has plain f16),
    /// f16, f32, joint (the default compression with `Channels::Joint`).
    #[arg(long, value_delimiter = ',', default_value = "auto,bilinear,nearest-views,nearest-views-lights,f32")]
    pub variants: Vec<String>,
    /// Modes to run (comma-separated): shadows, local, environment.
    #[arg(long, value_delimiter = ',', default_value = "shadows,local,environment")]
    pub modes: Vec<String>,
    /// Shadow-map side, texels.
    #[arg(long, default_value_t = 2048)]
    pub shadow_map: u32,
    /// Per-pass profile instead of the table: the process CPU ms per frame
    /// with passes left out one after the other (each pass's cost is the
    /// difference).
    #[arg(long)]
    pub profile: bool,
    /// Reuse the per-vertex pass and the shadow maps while the lighting is
    /// unchanged (the renderer's default): `on` measures a stream whose
    /// camera moves under fixed lighting (use with --orbit-deg), `off` a
    /// frame that recomputes everything, as after every change of light.
    #[arg(long, default_value = "off", value_parser = ["on", "off"])]
    pub lighting_cache: String,
    /// Also measure throughput on this many devices (each its own wgpu
    /// instance and device thread, with the assets resident on each): frame
    /// `n` renders on device `n mod N`, N frames in flight, encoded on
    /// another thread, as the service does with `--devices N`. On the
    /// software driver each device has its own queue thread and rasteriser
    /// threads, so two devices overlap one frame's serial work with the
    /// other's parallel work. 1: the one-device column only.
    #[arg(long, default_value_t = 1)]
    pub devices: usize,
}

/// CPU time of this process (every thread, the software driver's included),
/// seconds: `utime + stime` from `/proc/self/stat` (Linux; 0 elsewhere).
/// Unlike wall time it does not grow when other processes share the cores.
fn process_cpu_seconds() -> f64 {
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else { return 0.0 };
    // Fields after the parenthesised command name; utime and stime are fields 14 and 15.
    let Some(rest) = stat.rfind(')').map(|i| &stat[i + 2..]) else { return 0.0 };
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| f.get(i).and_then(|x| x.parse::<f64>().ok()).unwrap_or(0.0);
    (ticks(11) + ticks(12)) / 100.0
}

fn percentile(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * p).round() as usize]
}

/// Runs the benchmark and prints a Markdown table.
pub fn run(a: Args) -> Result<()> {
    let (tables, _, material_id) =
        Tables::load(&a.material).with_context(|| format!("reading {}", a.material.display()))?;
    let object = match &a.object {
        Some(p) if p.exists() => ObjectAsset::load(p).with_context(|| format!("reading {}", p.display()))?.0,
        _ => {
            let core = super::object::parse_core(&a.core)?;
            let mesh = super::object::load_mesh(None, Some(&a.builtin), 1.0)?;
            let t = Instant::now();
            let o = ObjectAsset::precompute(
                mesh,
                &tables,
                &material_id,
                &core,
                &ObjectSettings::default(),
                &|_| {},
                &AtomicBool::new(false),
            )?;
            eprintln!("object precompute: {:.1} s", t.elapsed().as_secs_f64());
            if let Some(p) = &a.object {
                o.save(p)?;
            }
            o
        }
    };
    let object = Arc::new(object);
    let auto = compress(&tables, Some(&material_id), &Options::default())?;
    let mut variants: Vec<(&str, Compressed)> = Vec::new();
    for v in &a.variants {
        variants.push(match v.as_str() {
            "auto" => ("auto", auto.clone()),
            // The default compression with bilinear lookups (16 (view,
            // light) products a pixel, against the default's 9).
            "bilinear" => ("auto, bilinear", auto.clone()),
            "nearest-views" => ("auto, nearest views", auto.clone()),
            "nearest-views-lights" => ("auto, nearest views and lights", auto.clone()),
            // One weight per term shared by the channels, RGB maps (a third
            // of the default's weight loads a pixel).
            "joint" => (
                "auto, joint channels",
                compress(&tables, Some(&material_id), &Options { channels: Channels::Joint, ..Options::default() })?,
            ),
            // The fewest bytes: the per-pixel arrays in unorm8 with per-view
            // scales and offsets, where the default stores them as plain f16.
            "smallest" => (
                "smallest",
                compress(
                    &tables,
                    Some(&material_id),
                    &Options { quant: Quant::Smallest { tolerance: 0.005 }, ..Options::default() },
                )?,
            ),
            "f16" => (
                "f16",
                compress(
                    &tables,
                    Some(&material_id),
                    &Options { quant: Quant::Fixed(Format::F16), ..Options::default() },
                )?,
            ),
            "f32" => (
                "f32",
                compress(
                    &tables,
                    Some(&material_id),
                    &Options { quant: Quant::Fixed(Format::F32), ..Options::default() },
                )?,
            ),
            other => return Err(anyhow!("unknown variant {other:?}")),
        });
    }
    for m in &a.modes {
        if !["shadows", "local", "environment"].contains(&m.as_str()) {
            return Err(anyhow!("unknown mode {m:?}"));
        }
    }
    if a.light.len() != 3 || a.light.iter().any(|x| !x.is_finite()) || a.light.iter().all(|&x| x == 0.0) {
        return Err(anyhow!("--light takes three finite numbers, not all zero: x,y,z"));
    }
    // A sky with a warm sun patch, as in the GPU tests.
    let sun = SkyPatch { theta: 0.6, phi: 1.0, half_theta: 0.2, half_phi: 0.3, radiance: 20.0 };
    let env = project(&synthetic_sky(128, 64, sun), &EnvSettings::default())?;
    if !(1..=4).contains(&a.devices) {
        return Err(anyhow!("--devices takes 1 to 4"));
    }
    let gpu = Gpu::start(&GpuOptions::default())?;
    let info = gpu.adapter_info().clone();
    let more: Vec<Gpu> = (1..a.devices).map(|_| Gpu::start(&GpuOptions::default())).collect::<Result<_, _>>()?;
    let camera = framing_camera(&object.mesh, DVec3::new(0.3, 0.5, 1.0), DVec3::Y);
    let sun = DirectionalLight { direction: DVec3::from_slice(&a.light), irradiance: [1.0; 3] };
    println!(
        "adapter: {} ({:?}, {:?}); {} vertices, {} triangles; {}x{} frames; {} CPU threads",
        info.name,
        info.device_type,
        info.backend,
        object.mesh.positions.len(),
        object.mesh.triangles.len(),
        a.size,
        a.size,
        std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
    );
    println!(
        "auto compression: k {}, {} bands; formats: maps {:?}, weights {:?}, shell SH {:?}, core {:?}",
        auto.k, auto.bands, auto.maps.format, auto.weights.format, auto.sh.format, auto.core.format
    );
    println!();
    if a.profile {
        println!("| variant | mode | pass | CPU ms / frame | frame with the passes above left out |");
        println!("|---|---|---|---|---|");
    } else {
        let n = a.devices;
        let (multi, dashes) =
            if n > 1 { (format!(" throughput fps, {n} devices |"), "---|") } else { (String::new(), "") };
        println!(
            "| variant | mode | GPU bytes (material, object) | upload ms | render ms (p50 / p90) | readback ms | PNG encode ms | EXR encode ms | latency ms | throughput fps |{multi} CPU ms / frame | vs CPU twin | vs bilinear CPU twin | shadow error |"
        );
        println!("|---|---|---|---|---|---|---|---|---|---|{dashes}---|---|---|---|");
    }
    for (name, material) in variants {
        let material = Arc::new(material);
        let (m2, o2) = (material.clone(), object.clone());
        let interp = match name {
            "auto, bilinear" => Interpolation::BILINEAR,
            "auto, nearest views" => Interpolation { views: Taps::Nearest, lights: Taps::Linear },
            "auto, nearest views and lights" => Interpolation { views: Taps::Nearest, lights: Taps::Nearest },
            _ => Interpolation::default(),
        };
        let cache = a.lighting_cache == "on";
        let make = |gpu: &Gpu, m2: Arc<Compressed>, o2: Arc<ObjectAsset>| -> Result<Resident> {
            gpu.run(move |ctx| -> Result<_, srtf::render::RenderError> {
                let r = Renderer::with_interpolation(&ctx.device, interp)?;
                r.set_lighting_cache(cache);
                let m = r.upload_material(ctx, &m2)?;
                let o = r.upload_object(ctx, &o2)?;
                Ok(Arc::new((r, m, o)))
            })?
            .map_err(|e| anyhow!("{e}"))
        };
        let upload = Instant::now();
        let resident = make(&gpu, m2, o2)?;
        // The material's upload compiles its shading pipelines.
        let upload_ms = upload.elapsed().as_secs_f64() * 1e3;
        // The same on the other devices, device 0 first.
        let mut devices: Vec<(&Gpu, Resident)> = vec![(&gpu, resident.clone())];
        for g in &more {
            devices.push((g, make(g, material.clone(), object.clone())?));
        }
        for (key, mode_name, mode, shadows) in [
            ("shadows", "local, shadows", Mode::Local, true),
            ("local", "local, no shadows", Mode::Local, false),
            ("environment", "environment", Mode::Environment, false),
        ] {
            if !a.modes.iter().any(|m| m == key) {
                continue;
            }
            let mut params = FrameParams::local(camera.clone(), a.size, a.size, sun.clone());
            params.mode = mode;
            params.shadows = shadows;
            params.shadow_map = a.shadow_map;
            if mode == Mode::Environment {
                params.lights.clear();
                params.environment = Some(env.clone());
            }
            let frame = |res: &Arc<(Renderer, srtf::render::gpu::GpuMaterial, srtf::render::gpu::GpuObject)>,
                         p: &FrameParams| {
                let (res, p) = (res.clone(), p.clone());
                gpu.run(move |ctx| res.0.render(ctx, &res.1, &res.2, &p, false))
            };
            if a.profile {
                profile(&gpu, &resident, &params, a.frames, name, mode_name)?;
                continue;
            }
            // Warm up (pipeline caches, target allocation), and check once.
            let first = frame(&resident, &params)??;
            // Against the CPU twin of the same lookups (the GPU's own
            // error), and against the bilinear one (what the variant's
            // lookups change).
            let rel_rms = |twin: &cpu::CpuFrame| {
                let (mut num, mut den) = (0.0f64, 0.0f64);
                for (g, c) in first.image.data.iter().zip(&twin.image.data) {
                    for k in 0..3 {
                        num += (g[k] as f64 - c[k] as f64).powi(2);
                        den += (c[k] as f64).powi(2);
                    }
                }
                (num / den).sqrt()
            };
            let twin = cpu::render_with(&object, &material, &params, interp)?;
            let twin_err = rel_rms(&twin);
            let bilinear_err = if interp == Interpolation::BILINEAR {
                twin_err
            } else {
                rel_rms(&cpu::render_with(&object, &material, &params, Interpolation::BILINEAR)?)
            };
            let (mut render, mut readback, mut png, mut exr, mut total) = (vec![], vec![], vec![], vec![], vec![]);
            // Frame n's parameters: the camera turned by n x `orbit_deg`
            // (every timed loop below orbits alike), made before the loops
            // so that framing the mesh is not timed.
            let orbit: Vec<FrameParams> = (0..a.frames)
                .map(|n| {
                    let mut p = params.clone();
                    if a.orbit_deg != 0.0 {
                        let phi = (n as f64 * a.orbit_deg).to_radians();
                        let towards = DVec3::new(0.3 * phi.cos() + phi.sin(), 0.5, phi.cos() - 0.3 * phi.sin());
                        p.camera = framing_camera(&object.mesh, towards, DVec3::Y);
                    }
                    p
                })
                .collect();
            let cpu0 = process_cpu_seconds();
            for p in &orbit {
                let f = frame(&resident, p)??;
                drop(f);
            }
            let cpu_ms = (process_cpu_seconds() - cpu0) * 1e3 / a.frames as f64;
            for p in &orbit {
                let t = Instant::now();
                let f = frame(&resident, p)??;
                let t1 = Instant::now();
                let _ = encode_png(&f.image, 0.0)?;
                let t2 = Instant::now();
                total.push((t2 - t).as_secs_f64() * 1e3);
                let _ = encode_exr(&f.image, 0.0)?;
                png.push((t2 - t1).as_secs_f64() * 1e3);
                exr.push(t2.elapsed().as_secs_f64() * 1e3);
                render.push(f.times.render_ms);
                readback.push(f.times.readback_ms);
            }
            // Throughput: encode on a second thread while the next frame
            // renders, on the first device, then on all of them.
            let fps = throughput(&devices[..1], &orbit)?;
            let multi =
                if devices.len() > 1 { format!(" {:.1} |", throughput(&devices, &orbit)?) } else { String::new() };
            // The shadow map's own error, as a share of pixels (after the
            // timed loops: the unshadowed frame changes the shadow maps'
            // cache key, and the first timed frame would redraw them): a covered
            // pixel is in shadow where shadows change its value by more
            // than 1 % (the twin's shadow rays, the GPU's map); the share is
            // of the pixels either puts in shadow that the other does not.
            let shadow_err = if shadows {
                let mut unshadowed = params.clone();
                unshadowed.shadows = false;
                let twin_lit = cpu::render_with(&object, &material, &unshadowed, interp)?;
                let gpu_lit = frame(&resident, &unshadowed)??;
                let in_shadow = |lit: &srtf::Rgb, shadowed: &srtf::Rgb| {
                    let (d, l) = (0..3).fold((0f32, 0f32), |(d, l), k| (d.max(lit[k] - shadowed[k]), l.max(lit[k])));
                    d > 0.01 * l
                };
                let (mut either, mut differ) = (0usize, 0usize);
                for i in 0..twin.image.data.len() {
                    let t = in_shadow(&twin_lit.image.data[i], &twin.image.data[i]);
                    let g = in_shadow(&gpu_lit.image.data[i], &first.image.data[i]);
                    either += (t || g) as usize;
                    differ += (t != g) as usize;
                }
                format!("{:.1} % of {either} px", 100.0 * differ as f64 / either.max(1) as f64)
            } else {
                "-".into()
            };
            println!(
                "| {name} | {mode_name} | {} + {} | {upload_ms:.0} | {:.1} / {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} |{multi} {cpu_ms:.0} | {:.1e} | {:.1e} | {shadow_err} |",
                resident.1.bytes,
                resident.2.bytes,
                percentile(&mut render, 0.5),
                percentile(&mut render, 0.9),
                percentile(&mut readback, 0.5),
                percentile(&mut png, 0.5),
                percentile(&mut exr, 0.5),
                percentile(&mut total, 0.5),
                fps,
                twin_err,
                bilinear_err
            );
        }
    }
    if a.profile {
        return Ok(());
    }
    println!();
    println!(
        "latency = render + readback + PNG encode of one frame (median); paper, Table 1: 31 fps local, 17 fps environment on a 2004 GPU"
    );
    Ok(())
}

type Resident = Arc<(Renderer, srtf::render::gpu::GpuMaterial, srtf::render::gpu::GpuObject)>;

/// Frames per second of `orbit` on N devices (one: the plain throughput):
/// frame `n` renders on device `n mod N`, N frames in flight, each
/// PNG-encoded on one encoder thread in frame order while the next renders
/// (the service's stream with N devices).
fn throughput(devices: &[(&Gpu, Resident)], orbit: &[FrameParams]) -> Result<f64> {
    let (tx, rx) = std::sync::mpsc::sync_channel::<Image>(1);
    let encoder = std::thread::spawn(move || {
        for img in rx {
            let _ = encode_png(&img, 0.0);
        }
    });
    // Warm up each device (its lighting cache, its first frame's allocations).
    for (gpu, res) in devices {
        let (res, p) = (res.clone(), orbit[0].clone());
        drop(gpu.run(move |ctx| res.0.render(ctx, &res.1, &res.2, &p, false))??);
    }
    let t = Instant::now();
    let mut in_flight = std::collections::VecDeque::new();
    for (n, p) in orbit.iter().enumerate() {
        let (gpu, res) = &devices[n % devices.len()];
        let (res, p) = (res.clone(), p.clone());
        in_flight.push_back(gpu.submit(move |ctx| res.0.render(ctx, &res.1, &res.2, &p, false))?);
        if in_flight.len() == devices.len() {
            let f = in_flight.pop_front().expect("N frames in flight").wait()??;
            tx.send(f.image).map_err(|_| anyhow!("encoder stopped"))?;
        }
    }
    for h in in_flight {
        tx.send(h.wait()??.image).map_err(|_| anyhow!("encoder stopped"))?;
    }
    drop(tx);
    encoder.join().map_err(|_| anyhow!("encoder panicked"))?;
    Ok(orbit.len() as f64 / t.elapsed().as_secs_f64())
}

/// Prints the CPU ms per frame of `params` with the passes left out one
/// after the other, from the last pass to the first.
fn profile(gpu: &Gpu, res: &Resident, params: &FrameParams, frames: usize, name: &str, mode: &str) -> Result<()> {
    let steps: [(&str, fn(&mut Skip)); 7] = [
        ("", |_| {}),
        ("resolve (shading)", |s| s.resolve = true),
        ("compaction", |s| s.compact = true),
        ("visibility draw", |s| s.visibility_draw = true),
        ("shadow draw", |s| s.shadow_draw = true),
        ("shadow clear", |s| s.shadow_pass = true),
        ("vertex pass", |s| s.vertex = true),
    ];
    let run = |skip: Skip| -> Result<f64> {
        let (res, p) = (res.clone(), params.clone());
        let frame = || {
            let (res, p) = (res.clone(), p.clone());
            gpu.run(move |ctx| res.0.render_skipping(ctx, &res.1, &res.2, &p, false, skip))
        };
        frame()??;
        let cpu0 = process_cpu_seconds();
        for _ in 0..frames {
            frame()??;
        }
        Ok((process_cpu_seconds() - cpu0) * 1e3 / frames as f64)
    };
    let mut skip = Skip::default();
    let mut times = Vec::new();
    for (_, f) in steps {
        f(&mut skip);
        times.push(run(skip)?);
    }
    println!("| {name} | {mode} | (whole frame) | {:.1} | |", times[0]);
    for i in 1..steps.len() {
        println!("| {name} | {mode} | {} | {:.1} | {:.1} |", steps[i].0, times[i - 1] - times[i], times[i]);
    }
    println!("| {name} | {mode} | rest: buffers, clears, submit, readback | {:.1} | |", times[steps.len() - 1]);
    Ok(())
}
