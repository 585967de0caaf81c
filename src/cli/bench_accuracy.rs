//! `srtf bench accuracy`: the model end to end against the reference on the
//! suite of [`srtf::accuracy`], written as a Markdown report with SVG
//! charts (the error by case and angle, and the error against precompute
//! time for the main knobs with the default marked) and the rows as JSON.

use anyhow::{Context, Result, bail};
use srtf::accuracy::report::{SweepPoint, cases_table, error_chart, rows_table, sweep_chart, sweep_table};
use srtf::accuracy::{
    CpuFrames, Frames, GpuFrames, PAIRS, Row, SPHERE_CASE, SPHERE_EMPTY_CASE, SPHERE_RADIUS_MM, compare, material,
    model, model_with, references, sphere, suite, summary,
};
use srtf::transport::{DEFAULT_DIRECTIONS, Settings, default_photons};
use std::fmt::Write;
use std::path::PathBuf;

/// Arguments of `srtf bench accuracy`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Where the report goes (created): accuracy.md, errors.svg,
    /// sweep.svg, rows.json.
    #[arg(long, default_value = "report/accuracy")]
    pub out: PathBuf,
    /// Texels per side of the materials (and pixels per side of each frame
    /// and reference image).
    #[arg(long, default_value_t = Settings::default().texels[0])]
    pub texels: usize,
    /// View and light directions per side of the materials (default: the
    /// precompute's).
    #[arg(long, default_value_t = DEFAULT_DIRECTIONS)]
    pub directions: usize,
    /// Photons per light of the materials (default: the precompute's for
    /// the estimator).
    #[arg(long)]
    pub photons: Option<u64>,
    /// The estimator of the materials (default: the precompute's): the
    /// photon estimator separates the gather's discretisation from the
    /// rest of the model's error.
    #[arg(long, value_enum, default_value = "gather")]
    pub estimator: super::bench::EstimatorArg,
    /// Settings of the gather estimator.
    #[command(flatten)]
    pub gather: super::precompute::GatherArgs,
    /// Samples per pixel of the reference (at the default 64 x 64 pixels
    /// a tile mean's standard error is about 0.15 %, 0.3 % at grazing
    /// light).
    #[arg(long, default_value_t = 64)]
    pub spp: u32,
    /// Only these cases (comma-separated names; default: all).
    #[arg(long, value_delimiter = ',')]
    pub cases: Vec<String>,
    /// Frames from the CPU twin instead of the GPU renderer.
    #[arg(long)]
    pub cpu: bool,
    /// Skip the curved case (the `skin1-shell` material on a sphere against
    /// the mesh reference, which runs with that case).
    #[arg(long)]
    pub no_mesh: bool,
    /// The case of the parameter sweep (photons per light, directions per
    /// side); `none` skips it.
    #[arg(long, default_value = "dense-layers")]
    pub sweep: String,
}

/// Runs the suite and writes the report.
pub fn run(a: Args) -> Result<()> {
    let all = suite();
    let cases: Vec<_> = if a.cases.is_empty() {
        all.clone()
    } else {
        let mut v = Vec::new();
        for n in &a.cases {
            match all.iter().find(|c| c.name == n) {
                Some(c) => v.push(c.clone()),
                None => bail!(
                    "--cases: no case {n:?}; the suite has {}",
                    all.iter().map(|c| c.name).collect::<Vec<_>>().join(", ")
                ),
            }
        }
        v
    };
    if a.sweep != "none" && !all.iter().any(|c| c.name == a.sweep) {
        bail!("--sweep: no case {:?}", a.sweep);
    }
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let mut frames: Box<dyn Frames> = if a.cpu {
        Box::new(CpuFrames)
    } else {
        Box::new(
            GpuFrames::start().map_err(|e| anyhow::anyhow!("the GPU did not start ({e}); --cpu uses the CPU twin"))?,
        )
    };
    let settings = Settings {
        texels: [a.texels, a.texels],
        view_n: a.directions,
        light_n: a.directions,
        light_group: a.directions * a.directions,
        photons: a.photons.unwrap_or_else(|| default_photons(a.estimator.into())),
        estimator: a.estimator.into(),
        gather: a.gather.settings()?,
        ..Settings::default()
    };
    settings.validate()?;
    let started = std::time::Instant::now();
    let (mut rows, mut runs) = (Vec::<Row>::new(), Vec::new());
    let mut sweep_refs = None;
    let mut curved = None;
    for case in &cases {
        eprintln!("{}: reference at {} pairs, {} spp", case.name, PAIRS.len(), a.spp);
        let refs = references(case, &PAIRS, a.texels, a.spp, 7)?;
        eprintln!("{}: model", case.name);
        let (tables, material_s) = material(case, &settings)?;
        let run = model_with(case, &tables, material_s, &PAIRS, frames.as_mut())?;
        if case.name == "skin1-shell" && !a.no_mesh {
            eprintln!("{SPHERE_CASE}: object, frames and mesh reference at {} spp", a.spp);
            let (r, s) = sphere(&tables, frames.as_mut(), a.texels, a.spp, 7)?;
            for (name, object_s) in [(SPHERE_CASE, s.object_s), (SPHERE_EMPTY_CASE, s.empty_object_s)] {
                let mine: Vec<Row> = r.iter().filter(|x| x.case == name).cloned().collect();
                let (rms, worst) = summary(&mine);
                eprintln!(
                    "{name}: mean error RMS {:.2} %, worst {:.2} %; object {object_s:.1} s",
                    100.0 * rms,
                    100.0 * worst
                );
            }
            curved = Some((r, s));
        }
        drop(tables);
        let mine = compare(case, &run, &refs);
        let (rms, worst) = summary(&mine);
        eprintln!(
            "{}: tile-mean error RMS {:.2} %, worst {:.2} %; material {:.1} s",
            case.name,
            100.0 * rms,
            100.0 * worst,
            run.material_s
        );
        if case.name == a.sweep {
            sweep_refs = Some((refs.clone(), (run.material_s, rms, worst)));
        }
        rows.extend(mine);
        runs.push(run);
    }
    // The sweep: one knob at a time from the defaults, on one case, against
    // the same reference images.
    let mut sweep = Vec::new();
    if a.sweep != "none" {
        let case = all.iter().find(|c| c.name == a.sweep).expect("checked above");
        let (refs, (material_s, rms, worst)) = match sweep_refs.take() {
            Some(found) => found,
            None => {
                eprintln!("sweep {}: reference and defaults", case.name);
                let refs = references(case, &PAIRS, a.texels, a.spp, 7)?;
                let run = model(case, &settings, &PAIRS, frames.as_mut())?;
                let (rms, worst) = summary(&compare(case, &run, &refs));
                (refs, (run.material_s, rms, worst))
            }
        };
        for (knob, value) in [("photons", settings.photons.to_string()), ("directions", a.directions.to_string())] {
            sweep.push(SweepPoint { knob: knob.into(), value, default: true, material_s, rms, worst });
        }
        let mut variants: Vec<(&str, String, Settings)> = Vec::new();
        for p in [settings.photons / 4, settings.photons / 2, settings.photons * 2] {
            variants.push(("photons", p.to_string(), Settings { photons: p, ..settings.clone() }));
        }
        for n in [a.directions - 2, a.directions + 2] {
            let s = Settings { view_n: n, light_n: n, light_group: n * n, ..settings.clone() };
            variants.push(("directions", n.to_string(), s));
        }
        for (knob, value, s) in variants {
            eprintln!("sweep {}: {knob} {value}", case.name);
            let run = model(case, &s, &PAIRS, frames.as_mut())?;
            let (rms, worst) = summary(&compare(case, &run, &refs));
            sweep.push(SweepPoint { knob: knob.into(), value, default: false, material_s: run.material_s, rms, worst });
        }
        let order = |p: &SweepPoint| (p.knob.clone(), (p.material_s * 1e3) as u64);
        sweep.sort_by_key(order);
    }

    // The report.
    let mut names: Vec<&str> = cases.iter().map(|c| c.name).collect();
    if let Some((r, _)) = &curved {
        names.extend([SPHERE_CASE, SPHERE_EMPTY_CASE]);
        rows.extend(r.iter().cloned());
    }
    std::fs::write(a.out.join("errors.svg"), error_chart(&rows, &names, &PAIRS).svg()?)?;
    if !sweep.is_empty() {
        std::fs::write(a.out.join("sweep.svg"), sweep_chart(&a.sweep, &sweep).svg()?)?;
    }
    std::fs::write(
        a.out.join("rows.json"),
        serde_json::to_string_pretty(
            &serde_json::json!({"rows": rows, "sweep": sweep, "sphere": curved.as_ref().map(|c| c.1)}),
        )?,
    )?;
    // The empty shell is a diagnostic of the core kernel, not the model.
    let model_rows: Vec<Row> = rows.iter().filter(|r| r.case != SPHERE_EMPTY_CASE).cloned().collect();
    let (rms, worst) = summary(&model_rows);
    let mut md = String::new();
    let cmd: Vec<String> = std::env::args().collect();
    let _ = writeln!(md, "# The model against the reference: accuracy suite\n");
    let _ = writeln!(
        md,
        "Generated by `{}` ({:.0} s; frames by the {}). Every case is a 0.8 mm tile of 16 x 16 voxels over a \
         homogeneous core, seen from straight above at one pixel per texel ({} x {} texels), shaded for the \
         pair's view direction; the view lies towards +x, the light towards -x. Materials at the defaults of \
         `srtf precompute` ({} x {} directions, {} photons per light, the {} estimator), objects on the \
         built-in slab mesh at the defaults of `srtf object`, compression at its defaults. The reference is \
         `srtf reference`'s layered-slab path tracer at {} samples per pixel.\n",
        cmd.join(" "),
        started.elapsed().as_secs_f64(),
        frames.name(),
        a.texels,
        a.texels,
        settings.view_n,
        settings.light_n,
        settings.photons,
        format!("{:?}", settings.estimator).to_lowercase(),
        a.spp
    );
    let _ = writeln!(
        md,
        "Over all cases, pairs and channels (the empty-shell diagnostic left out): tile-mean error RMS {:.2} %, \
         worst {:.2} %.\n",
        100.0 * rms,
        100.0 * worst
    );
    let _ = writeln!(md, "![tile-mean error by case](errors.svg)\n\n## Cases\n\n{}", cases_table(&cases, &runs, &rows));
    if let Some((r, s)) = &curved {
        let _ = writeln!(
            md,
            "## Curved: {SPHERE_CASE}\n\nThe skin1-shell material on a sphere of radius {} mm over a skin1 core \
             (one homogeneous medium, which `srtf reference`'s mesh tracer renders exactly), at the defaults of \
             `srtf object`, seen along +z at {} x {} pixels and lit 0/deg: deg degrees from the camera. Means \
             over the {} pixels the object covers fully. `{SPHERE_EMPTY_CASE}` is the same sphere under an \
             empty shell (`f_irra = mu_l`, `f_shell = f_back = 0`, `f_core = 1`, depth 0): the core kernel \
             alone, with a Lambertian exit and no single scattering, against the same reference. It shares \
             the errors of the flat `no-shell` case at oblique light, which every lit point has under back \
             light, so it bounds the core's part of the back-lit error rather than isolating it. Object {:.1} s \
             ({:.1} s under the empty shell), compression {:.1} s, frames {:.2} s, reference {:.1} s.\n\n{}",
            SPHERE_RADIUS_MM,
            a.texels,
            a.texels,
            s.pixels,
            s.object_s,
            s.empty_object_s,
            s.compress_s,
            s.frames_s,
            s.reference_s,
            rows_table(r)
        );
    }
    let _ = writeln!(md, "## Rows\n\n{}", rows_table(&rows));
    if !sweep.is_empty() {
        let _ = writeln!(
            md,
            "## Error against precompute time: {}\n\nOne knob at a time from the defaults, against the same \
             reference images.\n\n![error against time](sweep.svg)\n\n{}",
            a.sweep,
            sweep_table(&sweep)
        );
    }
    std::fs::write(a.out.join("accuracy.md"), md)?;
    println!(
        "wrote {}: {} rows, tile-mean error RMS {:.2} %, worst {:.2} % (the empty-shell diagnostic left out)",
        a.out.join("accuracy.md").display(),
        rows.len(),
        100.0 * rms,
        100.0 * worst
    );
    Ok(())
}
