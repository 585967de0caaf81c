//! Image output: linear float RGB EXR (the renderers' results and their
//! standard-error images) and tone-mapped 8-bit sRGB PNG (what a viewer sees).
//!
//! An [`Image`] is row-major with row 0 at the top. When an image shows one
//! tile of a slab (the reference renderer's output), its columns are the
//! volume's x index `i` and its rows run *down* the volume's y axis: row `r`
//! holds the texels with y index `j = height - 1 - r`, so image up is volume
//! +y. [`Image::from_texels`] and [`Image::to_texels`] convert to and from the
//! texel-ordered tables (`texel index = j * width + i`) the precompute uses.
//!
//! Every file is written atomically: to a temporary file in the target's
//! directory (created if missing), flushed, then renamed over the target, so
//! a reader never sees a half-written file. On Unix the file is mode 0644.

use std::io::{BufWriter, Write};
use std::path::Path;

use crate::Rgb;

/// Largest accepted image side, pixels (also the scene document's limit).
pub const MAX_SIDE: usize = 8192;

/// Bytes of a decoded float RGB image of `width x height` pixels.
pub fn decoded_bytes(width: usize, height: usize) -> u64 {
    width as u64 * height as u64 * 12
}

/// A process-wide budget of memory for images being decoded at once: a
/// compressed file of a few megabytes can decode to gigabytes (a
/// run-length `.hdr` of 8192^2 pixels is 805 MB as floats), so decodes
/// wait for room instead of all running at once ([`DecodeBudget::global`];
/// `srtf serve --decode-budget-mib`).
pub struct DecodeBudget {
    state: std::sync::Mutex<(u64, u64)>,
    freed: std::sync::Condvar,
}

/// Why a decode could not have its memory.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum BudgetError {
    /// One decode needs more than the whole budget.
    #[error("decoding needs {need} bytes, more than the whole decode budget of {limit} bytes")]
    TooLarge {
        /// Bytes asked for.
        need: u64,
        /// The budget.
        limit: u64,
    },
    /// Other decodes held the budget for the whole wait.
    #[error("other images are being decoded; no room for {need} bytes within {waited_s} s")]
    Busy {
        /// Bytes asked for.
        need: u64,
        /// Seconds waited.
        waited_s: u64,
    },
}

/// Memory held from a [`DecodeBudget`] until dropped.
pub struct DecodePermit<'a> {
    budget: &'a DecodeBudget,
    bytes: u64,
}

impl Drop for DecodePermit<'_> {
    fn drop(&mut self) {
        self.budget.state.lock().unwrap().0 -= self.bytes;
        self.budget.freed.notify_all();
    }
}

impl DecodeBudget {
    /// How long a decode waits for room.
    pub const WAIT: std::time::Duration = std::time::Duration::from_secs(30);

    /// A budget of `limit` bytes.
    pub fn new(limit: u64) -> DecodeBudget {
        DecodeBudget { state: std::sync::Mutex::new((0, limit)), freed: std::sync::Condvar::new() }
    }

    /// The process's budget: 1 GiB unless [`DecodeBudget::set_limit`] said otherwise.
    pub fn global() -> &'static DecodeBudget {
        static G: std::sync::OnceLock<DecodeBudget> = std::sync::OnceLock::new();
        G.get_or_init(|| DecodeBudget::new(1 << 30))
    }

    /// Sets the limit, bytes (decodes holding memory keep it).
    pub fn set_limit(&self, limit: u64) {
        self.state.lock().unwrap().1 = limit;
        self.freed.notify_all();
    }

    /// Holds `bytes` of the budget, waiting up to `wait` for room.
    pub fn acquire(&self, bytes: u64, wait: std::time::Duration) -> Result<DecodePermit<'_>, BudgetError> {
        let t0 = std::time::Instant::now();
        let mut st = self.state.lock().unwrap();
        loop {
            let (used, limit) = *st;
            if bytes > limit {
                return Err(BudgetError::TooLarge { need: bytes, limit });
            }
            if used + bytes <= limit {
                st.0 += bytes;
                return Ok(DecodePermit { budget: self, bytes });
            }
            let left = wait.saturating_sub(t0.elapsed());
            if left.is_zero() {
                return Err(BudgetError::Busy { need: bytes, waited_s: wait.as_secs() });
            }
            st = self.freed.wait_timeout(st, left).unwrap().0;
        }
    }

    /// Bytes held now.
    pub fn used(&self) -> u64 {
        self.state.lock().unwrap().0
    }
}

/// Errors reading or writing an image file. Each message includes its
/// cause (which is therefore not also reported as an error source).
#[derive(Debug, thiserror::Error)]
pub enum ImageError {
    /// The image's size and its pixel count disagree, or a side is 0 or too large.
    #[error("image of {width} x {height} pixels with {len} values is not valid: {rule}")]
    Shape {
        /// Width, pixels.
        width: usize,
        /// Height, pixels.
        height: usize,
        /// Number of pixel values held.
        len: usize,
        /// The rule that was broken.
        rule: &'static str,
    },
    /// The exposure is not finite.
    #[error("exposure {0} is not finite")]
    Exposure(f32),
    /// Creating, writing or renaming the file failed.
    #[error("{path}: {error}")]
    Io {
        /// The file concerned.
        path: String,
        /// The underlying error.
        error: std::io::Error,
    },
    /// The EXR encoder or decoder failed.
    #[error("{path}: EXR: {error}")]
    Exr {
        /// The file concerned.
        path: String,
        /// The underlying error.
        error: exr::error::Error,
    },
    /// The PNG encoder failed.
    #[error("{path}: PNG: {error}")]
    Png {
        /// The file concerned.
        path: String,
        /// The underlying error.
        error: image::ImageError,
    },
}

/// A linear RGB image, row-major, row 0 at the top.
#[derive(Clone, Debug, PartialEq)]
pub struct Image {
    /// Pixels per row.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// `width * height` linear RGB values; pixel `(x, row)` is at `row * width + x`.
    pub data: Vec<Rgb>,
}

impl Image {
    /// An image of the given size filled with one value.
    pub fn filled(width: usize, height: usize, value: Rgb) -> Image {
        Image { width, height, data: vec![value; width * height] }
    }

    /// The pixel in column `x` of row `row` (row 0 at the top).
    pub fn get(&self, x: usize, row: usize) -> Rgb {
        self.data[row * self.width + x]
    }

    /// Builds an image from a texel-ordered table: texel `(i, j)` at index
    /// `j * width + i`, `j` the y index (volume +y up), goes to row
    /// `height - 1 - j`.
    pub fn from_texels(width: usize, height: usize, texels: &[Rgb]) -> Result<Image, ImageError> {
        let img = Image { width, height, data: texels.to_vec() };
        img.check()?;
        Ok(Image { data: flip_rows(width, height, texels), ..img })
    }

    /// The texel-ordered table of this image: the inverse of [`Image::from_texels`].
    pub fn to_texels(&self) -> Vec<Rgb> {
        flip_rows(self.width, self.height, &self.data)
    }

    /// Checks that the sides are within `1..=MAX_SIDE` and the data length matches.
    pub fn check(&self) -> Result<(), ImageError> {
        let bad = |rule| Err(ImageError::Shape { width: self.width, height: self.height, len: self.data.len(), rule });
        if self.width == 0 || self.height == 0 {
            return bad("both sides must be at least 1");
        }
        if self.width > MAX_SIDE || self.height > MAX_SIDE {
            return bad("both sides must be at most 8192");
        }
        if self.data.len() != self.width * self.height {
            return bad("the data must hold width * height values");
        }
        Ok(())
    }
}

/// Reverses the order of the rows (row 0 <-> row height - 1).
fn flip_rows(width: usize, height: usize, data: &[Rgb]) -> Vec<Rgb> {
    let mut out = Vec::with_capacity(data.len());
    for r in (0..height).rev() {
        out.extend_from_slice(&data[r * width..(r + 1) * width]);
    }
    out
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> ImageError + '_ {
    move |error| ImageError::Io { path: path.display().to_string(), error }
}

/// Writes to a temporary file beside `path` with `fill`, then renames it over `path`.
fn write_atomically(
    path: &Path,
    fill: impl FnOnce(&mut BufWriter<&mut std::fs::File>) -> Result<(), ImageError>,
) -> Result<(), ImageError> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    std::fs::create_dir_all(dir).map_err(io_err(path))?;
    let mut tmp = tempfile::Builder::new().prefix(".srtf-").suffix(".tmp").tempfile_in(dir).map_err(io_err(path))?;
    // Temporary files are created private (0600); an image is for sharing.
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        tmp.as_file().set_permissions(std::fs::Permissions::from_mode(0o644)).map_err(io_err(path))?;
    }
    {
        let mut w = BufWriter::new(tmp.as_file_mut());
        fill(&mut w)?;
        w.flush().map_err(io_err(path))?;
    }
    tmp.as_file().sync_all().map_err(io_err(path))?;
    tmp.persist(path).map_err(|e| io_err(path)(e.error))?;
    Ok(())
}

/// Writes `img` as a linear float32 RGB OpenEXR file (one layer, channels R, G,
/// B, lossless ZIP compression), atomically.
pub fn write_exr(path: &Path, img: &Image) -> Result<(), ImageError> {
    use exr::prelude::*;
    img.check()?;
    let channels = SpecificChannels::rgb(|Vec2(x, y): Vec2<usize>| {
        let p = img.data[y * img.width + x];
        (p[0], p[1], p[2])
    });
    let layer = Layer::new((img.width, img.height), LayerAttributes::default(), Encoding::FAST_LOSSLESS, channels);
    let exr_image = exr::image::Image::from_layer(layer);
    write_atomically(path, |w| {
        exr_image.write().to_buffered(w).map_err(|error| ImageError::Exr { path: path.display().to_string(), error })
    })
}

/// Reads the first RGB(A) layer of an OpenEXR file as linear float RGB
/// (alpha, if any, is dropped).
pub fn read_exr(path: &Path) -> Result<Image, ImageError> {
    let exr_err = |error| ImageError::Exr { path: path.display().to_string(), error };
    let file = exr::prelude::read_first_rgba_layer_from_file(
        path,
        |res: exr::math::Vec2<usize>, _| Image::filled(res.0, res.1, [0.0; 3]),
        |img: &mut Image, pos: exr::math::Vec2<usize>, (r, g, b, _a): (f32, f32, f32, f32)| {
            let w = img.width;
            img.data[pos.1 * w + pos.0] = [r, g, b];
        },
    )
    .map_err(exr_err)?;
    let img = file.layer_data.channel_data.pixels;
    img.check()?;
    Ok(img)
}

/// The tone map of [`write_png`] for one linear value: scale by
/// `2^exposure`, clamp to [0, 1] (NaN maps to 0), encode with the sRGB
/// transfer function (IEC 61966-2-1), round to 8 bits.
pub fn tone_map(linear: f32, exposure: f32) -> u8 {
    let v = linear * exposure.exp2();
    let v = if v.is_nan() { 0.0 } else { v.clamp(0.0, 1.0) };
    let s = if v <= 0.003_130_8 { 12.92 * v } else { 1.055 * v.powf(1.0 / 2.4) - 0.055 };
    (s * 255.0 + 0.5).clamp(0.0, 255.0) as u8
}

/// [`tone_map`] for many values at one exposure, exactly, without a `powf`
/// per value. `tone_map` is monotone in its input, so the code of `x` is
/// the number of thresholds `t_c` (the smallest float whose code is at
/// least `c`, found once by bisection on the float's bits) that `x`
/// reaches. A table over the floats from `t_1` to `t_255`, binned by the
/// top 8 mantissa bits (256 bins an octave: sRGB spends at most about 74
/// codes an octave, and an exposure shifts whole octaves), gives each bin
/// the code of its lowest float; a value then steps past the threshold in
/// its bin, if it reaches it: one table load, one threshold load and a
/// compare, no branch on the data (a branchy walk cost 6-8 ns a value,
/// most of a 512^2 frame's PNG encode). Where a bin holds more than one
/// threshold (subnormal inputs at extreme exposures) the value steps on
/// past them one by one. Non-finite and negative inputs go through
/// `tone_map` itself.
pub struct ToneMap {
    exposure: f32,
    thresholds: [f32; 255],
    /// The smallest input that maps to the last reachable code.
    top: f32,
    /// The code that reaches: 255, or less at an exposure where no finite input reaches 255.
    top_code: u8,
    /// The bin of `thresholds[0]` (`to_bits() >> TONE_SHIFT`).
    base: u32,
    /// Per bin from `base` up to `top`'s, the code of the bin's lowest float.
    start: Vec<u8>,
    /// Whether some bin holds more than one threshold.
    multi: bool,
}

/// Mantissa bits a [`ToneMap`] bin drops (23 - 15 = 8 kept: 256 bins an octave).
const TONE_SHIFT: u32 = 15;

impl ToneMap {
    /// The thresholds for `exposure` (255 bisections of 31 steps) and the table.
    pub fn new(exposure: f32) -> ToneMap {
        let mut thresholds = [f32::INFINITY; 255];
        for (i, t) in thresholds.iter_mut().enumerate() {
            let c = i as u8 + 1;
            // The smallest non-negative finite float with code >= c, if any.
            let (mut lo, mut hi) = (0u32, f32::MAX.to_bits());
            if tone_map(f32::from_bits(hi), exposure) < c {
                continue;
            }
            while lo < hi {
                let mid = lo + (hi - lo) / 2;
                if tone_map(f32::from_bits(mid), exposure) >= c {
                    hi = mid;
                } else {
                    lo = mid + 1;
                }
            }
            *t = f32::from_bits(lo);
        }
        let top_code = thresholds.iter().filter(|t| t.is_finite()).count() as u8;
        let top = if top_code == 0 { f32::INFINITY } else { thresholds[top_code as usize - 1] };
        let code = |x: f32| thresholds.partition_point(|&t| t <= x) as u8;
        let (base, start, multi) = if top_code == 0 {
            (0, Vec::new(), false)
        } else {
            let base = thresholds[0].to_bits() >> TONE_SHIFT;
            let last = top.to_bits() >> TONE_SHIFT;
            let start: Vec<u8> = (base..=last).map(|b| code(f32::from_bits(b << TONE_SHIFT))).collect();
            // A bin holds more than one threshold if the next bin's code
            // (that of the first float past it) is two or more above its own.
            // (In u16: a bin's code may be 255.)
            let next = |i: usize| u16::from(start.get(i + 1).copied().unwrap_or(top_code));
            let multi = (0..start.len()).any(|i| next(i) > u16::from(start[i]) + 1);
            (base, start, multi)
        };
        ToneMap { exposure, thresholds, top, top_code, base, start, multi }
    }

    /// The image's 8-bit RGB bytes, row by row.
    pub fn bytes(&self, img: &Image) -> Vec<u8> {
        let mut out = vec![0u8; img.data.len() * 3];
        for (o, p) in out.iter_mut().zip(img.data.iter().flatten()) {
            *o = self.map(*p);
        }
        out
    }

    /// `tone_map(linear, exposure)`.
    #[inline]
    pub fn map(&self, linear: f32) -> u8 {
        if !(linear.is_finite() && linear >= 0.0) {
            return tone_map(linear, self.exposure);
        }
        if linear >= self.top {
            return self.top_code;
        }
        if linear < self.thresholds[0] {
            return 0;
        }
        // `thresholds[0] <= linear < top`: its bin is in the table, and its
        // code below `top_code`, so `c` indexes the thresholds.
        let mut c = self.start[((linear.to_bits() >> TONE_SHIFT) - self.base) as usize] as usize;
        c += usize::from(self.thresholds[c] <= linear);
        if self.multi {
            while self.thresholds[c] <= linear {
                c += 1;
            }
        }
        c as u8
    }
}

/// Writes `img` as an 8-bit sRGB PNG through [`tone_map`] (exposure scale
/// `2^exposure`, clamp, sRGB; no Reinhard or other compression), atomically.
pub fn write_png(path: &Path, img: &Image, exposure: f32) -> Result<(), ImageError> {
    use image::ImageEncoder;
    img.check()?;
    if !exposure.is_finite() {
        return Err(ImageError::Exposure(exposure));
    }
    let bytes = ToneMap::new(exposure).bytes(img);
    write_atomically(path, |w| {
        image::codecs::png::PngEncoder::new(w)
            .write_image(&bytes, img.width as u32, img.height as u32, image::ExtendedColorType::Rgb8)
            .map_err(|error| ImageError::Png { path: path.display().to_string(), error })
    })
}

/// `img` as 8-bit sRGB PNG bytes through [`tone_map`] (what [`write_png`]
/// writes), for a response body. Encoded with fast compression: a served
/// frame's latency matters more than its size.
pub fn encode_png(img: &Image, exposure: f32) -> Result<Vec<u8>, ImageError> {
    use image::ImageEncoder;
    img.check()?;
    if !exposure.is_finite() {
        return Err(ImageError::Exposure(exposure));
    }
    let bytes = ToneMap::new(exposure).bytes(img);
    let mut out = Vec::with_capacity(bytes.len() / 2);
    image::codecs::png::PngEncoder::new_with_quality(
        &mut out,
        image::codecs::png::CompressionType::Fast,
        image::codecs::png::FilterType::Sub,
    )
    .write_image(&bytes, img.width as u32, img.height as u32, image::ExtendedColorType::Rgb8)
    .map_err(|error| ImageError::Png { path: "(memory)".into(), error })?;
    Ok(out)
}

/// `img` times `2^exposure` as linear float32 RGB OpenEXR bytes (what
/// [`write_exr`] writes at exposure 0), for a response body.
pub fn encode_exr(img: &Image, exposure: f32) -> Result<Vec<u8>, ImageError> {
    use exr::prelude::*;
    img.check()?;
    if !exposure.is_finite() {
        return Err(ImageError::Exposure(exposure));
    }
    let k = exposure.exp2();
    let channels = SpecificChannels::rgb(|Vec2(x, y): Vec2<usize>| {
        let p = img.data[y * img.width + x];
        (p[0] * k, p[1] * k, p[2] * k)
    });
    let layer = Layer::new((img.width, img.height), LayerAttributes::default(), Encoding::FAST_LOSSLESS, channels);
    let mut out = std::io::Cursor::new(Vec::new());
    exr::image::Image::from_layer(layer)
        .write()
        .to_buffered(&mut out)
        .map_err(|error| ImageError::Exr { path: "(memory)".into(), error })?;
    Ok(out.into_inner())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_decode_budget_makes_decodes_wait_their_turn() {
        use std::time::{Duration, Instant};
        let b = std::sync::Arc::new(DecodeBudget::new(100));
        assert_eq!(
            b.acquire(101, Duration::ZERO).err(),
            Some(BudgetError::TooLarge { need: 101, limit: 100 }),
            "more than the whole budget is refused at once"
        );
        let first = b.acquire(60, Duration::ZERO).unwrap();
        assert_eq!(b.used(), 60);
        // No room for 60 more: a short wait gives up.
        assert!(matches!(b.acquire(60, Duration::from_millis(50)), Err(BudgetError::Busy { need: 60, .. })));
        assert!(b.acquire(40, Duration::ZERO).is_ok(), "what fits goes at once (and is released)");
        // A waiting decode starts when the first one ends.
        let b2 = b.clone();
        let t0 = Instant::now();
        let waiter = std::thread::spawn(move || b2.acquire(60, Duration::from_secs(10)).map(|_| t0.elapsed()));
        std::thread::sleep(Duration::from_millis(100));
        drop(first);
        let waited = waiter.join().unwrap().unwrap();
        assert!(waited >= Duration::from_millis(90), "{waited:?}");
        assert_eq!(b.used(), 0);
        assert_eq!(decoded_bytes(8192, 8192), 805_306_368);
    }

    fn ramp(w: usize, h: usize) -> Image {
        let data = (0..w * h).map(|n| [n as f32, -(n as f32) * 0.5, 1.0e-3 * n as f32 + 0.25]).collect();
        Image { width: w, height: h, data }
    }

    #[test]
    fn the_threshold_tone_map_equals_tone_map_everywhere() {
        // Every 997th float bit pattern over the non-negative floats, every
        // float of [0, 1] near the sRGB break and the codes' edges (dense),
        // and the special values; at exposures that scale up, down and out of range.
        let mut xs: Vec<f32> = (0..=f32::MAX.to_bits()).step_by(997).map(f32::from_bits).collect();
        xs.extend((0..200_000).map(|i| i as f32 / 150_000.0));
        xs.extend((0u32..20_000).map(|i| f32::from_bits(0.003_130_8f32.to_bits() - 10_000 + i)));
        xs.extend([0.0, -0.0, -1.0, f32::NAN, f32::INFINITY, f32::NEG_INFINITY, f32::MIN_POSITIVE, f32::MAX]);
        for exposure in [-200.0, -10.0, -1.0, 0.0, 0.5, 3.0, 20.0, 200.0] {
            let tm = ToneMap::new(exposure);
            // The one-step path at every exposure a frame uses (3264 bins
            // at 256 an octave); at 2^200 every positive float, subnormals
            // included, reaches 255 and one bin holds many thresholds, which
            // the loop serves (and this test checks exactly too).
            if exposure.abs() <= 20.0 {
                assert!(!tm.multi && tm.start.len() <= 3300, "exposure {exposure}: {} bins", tm.start.len());
            }
            assert_eq!(tm.multi, exposure == 200.0, "exposure {exposure}");
            for &x in &xs {
                assert_eq!(tm.map(x), tone_map(x, exposure), "x {x:e} ({:#x}), exposure {exposure}", x.to_bits());
            }
        }
    }

    #[test]
    fn exr_round_trips_exactly() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.exr");
        let img = ramp(5, 3);
        write_exr(&p, &img).unwrap();
        assert_eq!(read_exr(&p).unwrap(), img);
        // Overwriting an existing file works and leaves no temporary behind.
        write_exr(&p, &ramp(2, 7)).unwrap();
        assert_eq!(read_exr(&p).unwrap(), ramp(2, 7));
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn texel_order_flips_rows() {
        let img = ramp(3, 2);
        let t = img.to_texels();
        // Texel (i, j = 0) is the bottom row (row 1).
        assert_eq!(t[0], img.get(0, 1));
        assert_eq!(t[3 + 2], img.get(2, 0));
        assert_eq!(Image::from_texels(3, 2, &t).unwrap(), img);
        assert!(Image::from_texels(3, 2, &t[..5]).is_err());
    }

    #[test]
    fn tone_map_and_png() {
        assert_eq!(tone_map(0.0, 0.0), 0);
        assert_eq!(tone_map(1.0, 0.0), 255);
        assert_eq!(tone_map(0.25, 1.0), 188); // 0.5 linear -> 0.7354 sRGB
        assert_eq!(tone_map(f32::NAN, 0.0), 0);
        assert_eq!(tone_map(-3.0, 0.0), 0);
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.png");
        write_png(&p, &ramp(4, 4), -4.0).unwrap();
        let back = image::open(&p).unwrap().to_rgb8();
        assert_eq!(back.dimensions(), (4, 4));
        assert_eq!(back.get_pixel(1, 0).0[0], tone_map(1.0, -4.0));
        assert!(write_png(&p, &ramp(4, 4), f32::INFINITY).is_err());
        assert!(write_png(&p, &Image { width: 0, height: 0, data: vec![] }, 0.0).is_err());
        // The in-memory encoders give the same pixels.
        let png = image::load_from_memory(&encode_png(&ramp(4, 4), -4.0).unwrap()).unwrap().to_rgb8();
        assert_eq!(png, back);
        let bytes = encode_exr(&ramp(3, 2), 1.0).unwrap();
        let p2 = dir.path().join("b.exr");
        std::fs::write(&p2, bytes).unwrap();
        let e = read_exr(&p2).unwrap();
        assert_eq!(e.data[5], ramp(3, 2).data[5].map(|v| v * 2.0));
    }
}
