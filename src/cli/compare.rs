//! `srtf compare`: two linear EXR images of the same size, per channel: the
//! ratio of their means, the relative RMS of their difference, and, with a
//! standard-error image of the second, the difference in standard errors.

use anyhow::{Result, bail};
use srtf::image_io::read_exr;
use std::path::PathBuf;

/// Arguments of `srtf compare`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The image under test.
    pub image: PathBuf,
    /// The reference image.
    pub reference: PathBuf,
    /// The reference's standard-error image (e.g. `out.stderr.exr`).
    #[arg(long)]
    pub stderr: Option<PathBuf>,
}

/// Runs the command.
pub fn run(a: Args) -> Result<()> {
    let (x, r) = (read_exr(&a.image)?, read_exr(&a.reference)?);
    if (x.width, x.height) != (r.width, r.height) {
        bail!("sizes differ: {}x{} and {}x{}", x.width, x.height, r.width, r.height);
    }
    let se = a.stderr.as_ref().map(|p| read_exr(p)).transpose()?;
    for c in 0..3 {
        let (mut sx, mut sr, mut num, mut den, mut var) = (0.0f64, 0.0f64, 0.0f64, 0.0f64, 0.0f64);
        for p in 0..x.data.len() {
            let (a, b) = (x.data[p][c] as f64, r.data[p][c] as f64);
            sx += a;
            sr += b;
            num += (a - b).powi(2);
            den += b * b;
            if let Some(se) = &se {
                var += (se.data[p][c] as f64).powi(2);
            }
        }
        let n = x.data.len() as f64;
        let mean_se = var.sqrt() / n;
        print!(
            "channel {c}: mean {:.6} vs {:.6} (ratio {:.4}), relative RMS {:.4}",
            sx / n,
            sr / n,
            sx / sr,
            (num / den).sqrt()
        );
        if se.is_some() {
            print!(", mean difference {:+.1} standard errors", (sx - sr) / n / mean_se);
        }
        println!();
    }
    Ok(())
}
