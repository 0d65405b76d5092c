//! The image-matching algorithm (IMA) of Bellotto et al. (seed 003): table 1 (slot matching
//! by NCC rescaled to [0, 1], then best-match extraction with wrap-around, and the black-zone
//! rule used while a panorama is built), table 2 (digital zoom), equations 1 (visual compass)
//! and 4 (zoom-out factor), and the panorama construction of section 3.2.
//!
//! Conventions: columns and slots are 0-based here (`col` 0 is the panorama's zero
//! direction); the paper's COL is `col + 1`. Images are grey, row-major, f32 in 0..=255.
//!
//! Implementation notes:
//! - NCC of a slot and a region is rescaled to `(1 + ncc) / 2`. A side whose sum of squared
//!   deviations is below `1e-6 ×` its pixel count counts as zero-variance and gives exactly
//!   0.5 (the same test in [`ima_reference`] and [`Panorama::ima`]), so the black rule's
//!   "MATCH_VAL = 0.5" is an exact comparison.
//! - Table 1's MATCH_SLOT starts as "no slot"; with the strict `>` the first slot wins a
//!   column where all slots score alike (e.g. a black zone, where every slot scores 0.5).
//!   The black rule at the first slot (paper's n = 1, a division by zero) adds nothing.
//! - The cross terms of a slot against all `w` panorama columns, `cross[c] = Σ_{r,k} α[r][k] ·
//!   P[row0 + r][(c + k) mod w]` over the slot's mean-removed pixels `α`, are computed through
//!   spectra: per row, the slot's taps and the panorama row (extended periodically to an FFT
//!   length L >= w + W_slot − 1, the smallest 2^a·3^b·5^c, so the circular correlation of
//!   length L equals the wrap-around one for every column) are transformed, `Σ_r conj(A_r) ·
//!   P_r` is summed over the rows and one inverse FFT gives all columns. [`Panorama`] keeps
//!   its rows' half spectra (minus the image mean, for conditioning) at the length for the
//!   seed's 9-column slots (565 columns: 576), and at a longer one made on first use for a
//!   wider slot; a [`Query`] keeps an image's slot spectra per FFT length, so an image
//!   compared with a whole map is transformed once (panoramas of nearly the same width share
//!   L). Per comparison this is
//!   N_s · H · (L/2 + 1) complex multiply-adds and N_s inverse FFTs instead of
//!   N_s · W_slot · H · W multiply-adds (4.4× fewer at 72x58 against 576 columns). The
//!   transforms and everything after the product run in f64; the spectra are stored, and
//!   their products summed over the rows, in f32 (as OpenCV's matchTemplate computes): that
//!   halves the work and the memory of the one step that dominates a large map, and
//!   BEST_MATCH agrees with [`ima_reference`] to about 1e-8 (the tests require 1e-6 and the
//!   same COL; the demo trial's tables, node estimates and findings do not change beyond
//!   that). The rounding error of a region's VAL grows as the panorama row's spread over the
//!   region's: next to a nearly flat wall (grey-level SD 0.5 in a textured panorama) it was
//!   8e-8 (the test allows 1e-5); a region flatter than `ZERO_VARIANCE_SSD_PER_PX` is
//!   exactly 0.5. The accumulation runs with AVX2 + FMA
//!   where the CPU has them (detected at run time), portable code otherwise. Both sides'
//!   spectra are stored blocked by frequency (8 at a time, real parts then imaginary: 64
//!   bytes a row), so the product reads each block's rows in order with four sums per
//!   frequency, even and odd rows apart (eight independent chains of one register each),
//!   and [`ima_zoomed_all`] multiplies one block of an image's spectra (30 KB at 72x58) with
//!   up to [`MAP_BATCH`] panoramas while it is in cache, asking for the next panorama's
//!   block ahead (a large map's spectra come from memory); a last block of one or two
//!   frequencies (576's Nyquist) is summed lane by lane instead of as a padded block. Each
//!   inverse FFT's output goes straight into that slot's pass over every column (VAL, then
//!   MATCH_SLOT and MATCH_VAL by selects, vectorized), with 1/L folded into the slot's
//!   1/√ssd. Spectra buffers of dropped queries and the product buffer are reused (fresh
//!   pages cost more than the arithmetic on some machines). Region sums of
//!   squared deviations (and their inverse square roots) come from per-column means and sums
//!   of squared deviations of the band by the parallel-variance formula, cached per
//!   (band, slot width): they do not depend on the image.
//! - [`build_panorama`]: the panorama starts black (0) with every column marked "empty"; the
//!   first snapshot is written at column 0. Each next snapshot is matched by table 1 with the
//!   black rule against the panorama so far, where a region that touches an empty column
//!   counts as black (zero-variance, VAL = 0.5 for every slot), not only a region that is
//!   entirely black. Without that, the slot straddling the filled/black boundary scores
//!   neither its own match nor the black rule, adds 0 and drags the extrapolated mean down
//!   (two good slots + one straddling slot → 2/3), so a wrong placement whose single
//!   overlapping slot correlates by chance (smooth scenes: 0.9+) wins. COL is the
//!   best-scoring column among those whose left edge lies on an already filled column (the
//!   turn is clockwise and consecutive snapshots overlap, so the new one starts inside the
//!   filled part; this also keeps all-black placements, which the literal table scores 0.5
//!   because slot 1 "wins" a black column, out of the search). When no such column scores
//!   above 0 all columns are searched. The snapshot is then written into the still-empty
//!   columns it covers (wrapping); filled columns are never overwritten. "Black" is tracked
//!   by the empty mask, not by pixel value, so dark scene content is not mistaken for it.

/// A grey image, row-major (`px[row * w + col]`). Precondition everywhere in this module:
/// `px.len() == w * h` (the matching functions panic with a message otherwise).
#[derive(Debug, Clone, PartialEq)]
pub struct Grey {
    pub w: usize,
    pub h: usize,
    pub px: Vec<f32>,
}

/// What one IMA call returns.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImaOutput {
    /// BEST_MATCH / N_s, in [0, 1].
    pub best_match: f64,
    /// The panorama column (0-based) where the new image's left edge matches best.
    pub col: usize,
}

/// Which comparison of table 2 won.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Zoom {
    None,
    In,
    Out,
}

/// Table 2's result: the best of the plain, zoomed-in and zoomed-out comparisons.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ZoomOutput {
    pub best_match: f64,
    /// Column of the UNZOOMED image's left edge implied by the winning comparison (the
    /// zoomed image's centre put back where the plain image's centre would be), 0-based,
    /// modulo the panorama width: the compass reads this.
    pub col: usize,
    pub zoom: Zoom,
}

/// A region (or slot) whose sum of squared deviations is below this times its pixel count
/// is zero-variance: its NCC is 0, its VAL exactly 0.5.
const ZERO_VARIANCE_SSD_PER_PX: f64 = 1e-6;

/// MATCH_SLOT's initial "no slot" (the paper's 0).
const NO_SLOT: usize = usize::MAX;

/// The result of a degenerate call (no slot has a column, no rows, an empty panorama).
const NO_MATCH: ImaOutput = ImaOutput {
    best_match: 0.0,
    col: 0,
};

fn check_grey(g: &Grey, what: &str) {
    assert_eq!(
        g.px.len(),
        g.w * g.h,
        "{what}: px.len() must be w * h ({} × {})",
        g.w,
        g.h
    );
}

fn is_zero_variance(ssd: f64, n_px: usize) -> bool {
    // NaN counts as zero-variance (no structure to correlate).
    ssd.is_nan() || ssd < ZERO_VARIANCE_SSD_PER_PX * n_px as f64
}

/// VAL from the cross term and both sums of squared deviations (both non-zero-variance).
fn ncc_val(cross: f64, ssd_a: f64, ssd_b: f64) -> f64 {
    let ncc = (cross / (ssd_a * ssd_b).sqrt()).clamp(-1.0, 1.0);
    (1.0 + ncc) / 2.0
}

/// Table 1 literally (O(N_s · W_ref · W_slot · H)): the reference the fast version is tested
/// against. `reference.h` must equal `new.h` and `reference.w >= new.w`;
/// W_slot = new.w / slots (integer division; columns past slots · W_slot are unused).
/// `black_rule`: apply the "else if MATCH_VAL[i] = 0.5" branch (panorama building).
///
/// Panics when `reference.h != new.h`. Degenerate inputs (`slots == 0`, W_slot = 0, no rows,
/// an empty reference) give `best_match` 0 at `col` 0.
#[allow(clippy::needless_range_loop)] // table 1's loops, kept literal
pub fn ima_reference(new: &Grey, reference: &Grey, slots: usize, black_rule: bool) -> ImaOutput {
    check_grey(new, "ima_reference: new image");
    check_grey(reference, "ima_reference: reference");
    assert_eq!(
        reference.h, new.h,
        "ima_reference: the reference must have the new image's height"
    );
    let w_ref = reference.w;
    let h = new.h;
    if slots == 0 || w_ref == 0 || h == 0 {
        return NO_MATCH;
    }
    let w_slot = new.w / slots;
    if w_slot == 0 {
        return NO_MATCH;
    }
    let n_px = w_slot * h;
    let npx = n_px as f64;
    let new_at = |r: usize, x: usize| f64::from(new.px[r * new.w + x]);
    let ref_at = |r: usize, x: usize| f64::from(reference.px[r * w_ref + x % w_ref]);

    // First part: slot matching.
    let mut val = vec![0.0f64; w_ref];
    let mut match_slot = vec![NO_SLOT; w_ref];
    let mut match_val = vec![0.0f64; w_ref];
    for n in 0..slots {
        let x0 = n * w_slot;
        // NCC(slot_n, I_ref, VAL)
        for c in 0..w_ref {
            let mut sum_a = 0.0;
            let mut sum_b = 0.0;
            for k in 0..w_slot {
                for r in 0..h {
                    sum_a += new_at(r, x0 + k);
                    sum_b += ref_at(r, c + k);
                }
            }
            let mean_a = sum_a / npx;
            let mean_b = sum_b / npx;
            let (mut cross, mut ssd_a, mut ssd_b) = (0.0, 0.0, 0.0);
            for k in 0..w_slot {
                for r in 0..h {
                    let da = new_at(r, x0 + k) - mean_a;
                    let db = ref_at(r, c + k) - mean_b;
                    cross += da * db;
                    ssd_a += da * da;
                    ssd_b += db * db;
                }
            }
            val[c] = if is_zero_variance(ssd_a, n_px) || is_zero_variance(ssd_b, n_px) {
                0.5
            } else {
                ncc_val(cross, ssd_a, ssd_b)
            };
        }
        for c in 0..w_ref {
            if val[c] > match_val[c] {
                match_slot[c] = n;
                match_val[c] = val[c];
            }
        }
    }

    // Second part: best match extraction.
    let mut best_match = 0.0;
    let mut col = 0;
    for c in 0..w_ref {
        let mut sum = 0.0;
        for n in 0..slots {
            let i = (c + n * w_slot) % w_ref;
            if match_slot[i] == n {
                sum += match_val[i];
            } else if black_rule && match_val[i] == 0.5 && n > 0 {
                // paper: SUM / (n − 1) with 1-based n
                sum += sum / n as f64;
            }
        }
        if sum > best_match {
            best_match = sum;
            col = c;
        }
    }
    ImaOutput {
        best_match: best_match / slots as f64,
        col,
    }
}

/// `j mod w` for `j < 2w`.
#[inline]
fn wrap(j: usize, w: usize) -> usize {
    if j >= w {
        j - w
    } else {
        j
    }
}

/// Table 1's first part: MATCH_SLOT and MATCH_VAL per panorama column.
struct MatchTables {
    match_slot: Vec<usize>,
    match_val: Vec<f64>,
    w_slot: usize,
    slots: usize,
}

impl MatchTables {
    /// Table 1's second part: SUM per column `c` (not yet divided by N_s).
    fn sums(&self, black_rule: bool) -> Vec<f64> {
        let w_ref = self.match_val.len();
        if !black_rule {
            return self.plain_sums();
        }
        (0..w_ref)
            .map(|c| {
                let mut sum = 0.0;
                // i = (c + n · W_slot) mod W_ref, stepped (W_slot <= W_ref).
                let mut i = c;
                for n in 0..self.slots {
                    if self.match_slot[i] == n {
                        sum += self.match_val[i];
                    } else if self.match_val[i] == 0.5 && n > 0 {
                        sum += sum / n as f64;
                    }
                    i = wrap(i + self.w_slot, w_ref);
                }
                sum
            })
            .collect()
    }

    /// [`MatchTables::sums`] without the black rule, slot by slot over every column: each
    /// column's SUM adds its slots' values in slot order as table 1 does (the same sums, bit
    /// for bit), and each slot's pass reads the tables in two contiguous runs (column `c`
    /// reads `(c + n · W_slot) mod W_ref`), which vectorizes.
    fn plain_sums(&self) -> Vec<f64> {
        let w_ref = self.match_val.len();
        let mut sums = vec![0.0f64; w_ref];
        let mut shift = 0;
        for n in 0..self.slots {
            let (head, tail) = sums.split_at_mut(w_ref - shift);
            let add = |out: &mut [f64], slot: &[usize], val: &[f64]| {
                for ((o, &s), &v) in out.iter_mut().zip(slot).zip(val) {
                    // Adding 0 leaves the sum as it is: a select, not a branch.
                    *o += if s == n { v } else { 0.0 };
                }
            };
            add(head, &self.match_slot[shift..], &self.match_val[shift..]);
            add(tail, &self.match_slot[..shift], &self.match_val[..shift]);
            shift = wrap(shift + self.w_slot, w_ref);
        }
        sums
    }

    /// The first column with the largest SUM among `allowed` ones (strict `>` from 0, as in
    /// table 1), with BEST_MATCH / N_s.
    fn best(&self, sums: &[f64], allowed: impl Fn(usize) -> bool) -> ImaOutput {
        let mut best_match = 0.0;
        let mut col = 0;
        for (c, &s) in sums.iter().enumerate() {
            if s > best_match && allowed(c) {
                best_match = s;
                col = c;
            }
        }
        ImaOutput {
            best_match: best_match / self.slots as f64,
            col,
        }
    }
}

/// Per-column mean and sum of squared deviations over rows `[row0, row0 + h)` of a
/// row-major store with row stride `stride`; the first `w` columns.
fn column_stats(
    rm: &[f64],
    stride: usize,
    w: usize,
    row0: usize,
    h: usize,
) -> (Vec<f64>, Vec<f64>) {
    let mut mean = vec![0.0f64; w];
    let mut ssd = vec![0.0f64; w];
    if h == 0 {
        return (mean, ssd);
    }
    for r in row0..row0 + h {
        for (m, &x) in mean.iter_mut().zip(&rm[r * stride..r * stride + w]) {
            *m += x;
        }
    }
    for m in &mut mean {
        *m /= h as f64;
    }
    for r in row0..row0 + h {
        for ((s, &m), &x) in ssd
            .iter_mut()
            .zip(&mean)
            .zip(&rm[r * stride..r * stride + w])
        {
            *s += (x - m) * (x - m);
        }
    }
    (mean, ssd)
}

/// The slot width a panorama's row spectra are made for when it is prepared: the seed's
/// 72-column image in 8 slots. Its FFT length also serves narrower slots (a zoomed-out
/// image's); a wider slot's length is made on first use and kept ([`Panorama::row_spectra`]).
/// The length is the smallest that holds the wrap, because the product's cost grows with
/// it (565 columns: 576 for 9-column slots, where a margin for 17-column slots took 600).
const PLANNED_SLOT_W: usize = 9;

/// The FFT length for a panorama of width `w` and slots of `w_slot` columns: the smallest
/// 2^a·3^b·5^c that holds `w + w_slot − 1` samples, so the circular correlation of length L
/// of a slot with the periodically extended row equals the wrap-around correlation of
/// width `w` for every column. One length serves every panorama of nearly the same width, so
/// an image's slot spectra are made once for the whole map.
fn fft_len(w: usize, w_slot: usize) -> usize {
    let need = (w + w_slot.max(1) - 1).max(2);
    let mut best = usize::MAX;
    let mut p2 = 1usize;
    while p2 < 2 * need {
        let mut p3 = p2;
        while p3 < 2 * need {
            let mut p5 = p3;
            while p5 < 2 * need {
                if p5 >= need && p5 < best {
                    best = p5;
                }
                p5 *= 5;
            }
            p3 *= 3;
        }
        p2 *= 2;
    }
    best
}

thread_local! {
    /// realfft plans by length (a planner per thread: plans are cached, so each length is
    /// planned once per thread).
    static FFT_PLANNER: std::cell::RefCell<realfft::RealFftPlanner<f64>> =
        std::cell::RefCell::new(realfft::RealFftPlanner::new());
}

fn forward_plan(l: usize) -> std::sync::Arc<dyn realfft::RealToComplex<f64>> {
    FFT_PLANNER.with(|p| p.borrow_mut().plan_fft_forward(l))
}

fn inverse_plan(l: usize) -> std::sync::Arc<dyn realfft::ComplexToReal<f64>> {
    FFT_PLANNER.with(|p| p.borrow_mut().plan_fft_inverse(l))
}

/// `$wide`: kernel `$f::<true>` (fused multiply-adds) compiled for AVX2 + FMA, for [`simd!`].
macro_rules! avx2_kernel {
    ($wide:ident = $f:ident($($a:ident: $t:ty),*)) => {
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx2,fma")]
        #[allow(clippy::too_many_arguments)] // the kernel's own arguments
        fn $wide($($a: $t),*) {
            $f::<true>($($a),*);
        }
    };
}
/// `$wide(args)` (see [`avx2_kernel!`]) where `$avx2` ([`use_avx2`]), else the portable
/// `$f::<false>(args)`.
macro_rules! simd {
    ($avx2:expr, $wide:ident / $f:ident($($arg:expr),*)) => {{
        #[cfg(target_arch = "x86_64")]
        if $avx2 {
            // SAFETY: use_avx2() checked that this CPU has AVX2 and FMA.
            unsafe { $wide($($arg),*) };
        } else {
            $f::<false>($($arg),*);
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            let _ = $avx2;
            $f::<false>($($arg),*);
        }
    }};
}
/// Frequencies per block of the spectra's blocked layout: a block holds BLOCK real parts
/// then BLOCK imaginary parts, so one row's block (f32) is one AVX2 register of each, 64
/// bytes.
const BLOCK: usize = 8;

/// A last block holding at most this many frequencies is summed lane by lane
/// ([`spectra_product`]): cheaper than a padded block of BLOCK lanes.
const SCALAR_TAIL: usize = 2;

/// Values per block (real and imaginary parts).
const BLOCK_VALUES: usize = 2 * BLOCK;

/// Blocks of `nf` frequencies (the last one padded with zeros).
fn blocks(nf: usize) -> usize {
    nf.div_ceil(BLOCK)
}

/// Half spectra (`l / 2 + 1` frequencies) of the rows of a row-major store of width `w`,
/// each row extended periodically to length `l`, blocked by frequency:
/// `blk[(block · h + row) · BLOCK_VALUES ..]`, so the rows a comparison sums over lie
/// together for each block of frequencies.
struct RowSpectra {
    l: usize,
    h: usize,
    blk: Vec<f32>,
}

impl RowSpectra {
    fn new(rows: &[f64], w: usize, h: usize, l: usize) -> RowSpectra {
        let nf = l / 2 + 1;
        let mut blk = vec![0.0f32; blocks(nf) * h * BLOCK_VALUES];
        let plan = forward_plan(l);
        let mut input = plan.make_input_vec();
        let mut output = plan.make_output_vec();
        let mut scratch = plan.make_scratch_vec();
        for r in 0..h {
            let row = &rows[r * w..(r + 1) * w];
            for (j, x) in input.iter_mut().enumerate() {
                *x = row[j % w];
            }
            plan.process_with_scratch(&mut input, &mut output, &mut scratch)
                .expect("realfft: buffers made by the plan");
            for (f, z) in output.iter().enumerate() {
                let o = ((f / BLOCK) * h + r) * BLOCK_VALUES + f % BLOCK;
                blk[o] = z.re as f32;
                blk[o + BLOCK] = z.im as f32;
            }
        }
        RowSpectra { l, h, blk }
    }
}

/// One image's slots for table 1: each slot's sum of squared deviations (in the reference's
/// summation order, so the zero-variance test agrees exactly), and the half spectra, at one
/// FFT length, of its mean-removed rows placed at sample 0, blocked by frequency:
/// `blk[((block · slots + slot) · h + row) · BLOCK_VALUES ..]`, the order
/// [`spectra_product`] reads them in.
struct SlotSpectra {
    w_slot: usize,
    h: usize,
    nf: usize,
    ssd_a: Vec<f64>,
    zero_a: Vec<bool>,
    blk: Vec<f32>,
}

/// Spectra buffers of dropped [`SlotSpectra`], kept for the next ones: an image's spectra
/// take megabytes, and on some machines touching fresh pages costs more than computing them
/// (measured with f64 spectra: 2.3 MB fresh per image, 1.0 ms of page faults against 0.5 ms
/// of arithmetic; f32 spectra are half that size).
static SPARE_SPECTRA: std::sync::Mutex<Vec<Vec<f32>>> = std::sync::Mutex::new(Vec::new());

/// At most this many spare buffers are kept (a localization step holds three images).
const SPARE_SPECTRA_MAX: usize = 8;

/// A zeroed buffer of `len` values, a spare one when there is one.
fn spectra_buffer(len: usize) -> Vec<f32> {
    let spare = SPARE_SPECTRA
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .pop();
    match spare {
        Some(mut b) => {
            b.clear();
            b.resize(len, 0.0);
            b
        }
        None => vec![0.0f32; len],
    }
}

impl Drop for SlotSpectra {
    fn drop(&mut self) {
        let b = std::mem::take(&mut self.blk);
        if b.capacity() > 0 {
            let mut spare = SPARE_SPECTRA.lock().unwrap_or_else(|e| e.into_inner());
            if spare.len() < SPARE_SPECTRA_MAX {
                spare.push(b);
            }
        }
    }
}

impl SlotSpectra {
    /// `slots >= 1` and `new.w / slots >= 1` (checked by the caller).
    fn new(new: &Grey, slots: usize, l: usize) -> SlotSpectra {
        let (h, w_slot) = (new.h, new.w / slots);
        let n_px = w_slot * h;
        let npx = n_px as f64;
        let nf = l / 2 + 1;
        let nb = blocks(nf);
        // e^{-2πi f k / L} for the slot's w_slot taps, blocked as the spectra:
        // tw[(block · w_slot + k) · BLOCK_VALUES ..], from one table of L angles.
        let base: Vec<(f64, f64)> = (0..l)
            .map(|j| (std::f64::consts::TAU * j as f64 / l as f64).sin_cos())
            .collect();
        let mut tw = vec![0.0f64; nb * w_slot * BLOCK_VALUES];
        for b in 0..nb {
            for k in 0..w_slot {
                let o = (b * w_slot + k) * BLOCK_VALUES;
                for i in (0..BLOCK).filter(|i| b * BLOCK + i < nf) {
                    let (s, c) = base[((b * BLOCK + i) * k) % l];
                    tw[o + i] = c;
                    tw[o + BLOCK + i] = -s;
                }
            }
        }
        let mut ssd_a = vec![0.0f64; slots];
        let mut zero_a = vec![false; slots];
        // The mean-removed taps of every slot row: alpha[(n · h + r) · w_slot + k].
        let mut alpha = vec![0.0f64; slots * h * w_slot];
        for n in 0..slots {
            let x0 = n * w_slot;
            let pixel = |r: usize, k: usize| f64::from(new.px[r * new.w + x0 + k]);
            let mut sum = 0.0;
            for k in 0..w_slot {
                for r in 0..h {
                    sum += pixel(r, k);
                }
            }
            let mean = sum / npx;
            let mut ss = 0.0;
            for k in 0..w_slot {
                for r in 0..h {
                    let d = pixel(r, k) - mean;
                    ss += d * d;
                }
            }
            ssd_a[n] = ss;
            zero_a[n] = is_zero_variance(ss, n_px);
            for r in 0..h {
                for k in 0..w_slot {
                    alpha[(n * h + r) * w_slot + k] = pixel(r, k) - mean;
                }
            }
        }
        // Block by block (its twiddles stay in cache), every live slot row in the order the
        // blocks are stored; zero-variance slots keep zero spectra.
        let mut blk = spectra_buffer(nb * slots * h * BLOCK_VALUES);
        let per_block = slots * h * BLOCK_VALUES;
        let avx2 = use_avx2();
        for (b, out) in blk.chunks_exact_mut(per_block).enumerate() {
            let t = &tw[b * w_slot * BLOCK_VALUES..(b + 1) * w_slot * BLOCK_VALUES];
            for n in (0..slots).filter(|&n| !zero_a[n]) {
                let out = &mut out[n * h * BLOCK_VALUES..(n + 1) * h * BLOCK_VALUES];
                let taps = &alpha[n * h * w_slot..(n + 1) * h * w_slot];
                simd!(avx2, taps_spectra_avx2 / taps_spectra(out, taps, t));
            }
        }
        SlotSpectra {
            w_slot,
            h,
            nf,
            ssd_a,
            zero_a,
            blk,
        }
    }
}

/// One row's block of a spectra product into the sums `[re·re, im·im, re·im, im·re]`.
#[inline(always)]
fn product_row<const FUSED: bool>(
    s: &mut [[f32; BLOCK]; 4],
    a: &[f32; BLOCK_VALUES],
    p: &[f32; BLOCK_VALUES],
) {
    for i in 0..BLOCK {
        s[0][i] = maddf::<FUSED>(a[i], p[i], s[0][i]);
        s[1][i] = maddf::<FUSED>(a[BLOCK + i], p[BLOCK + i], s[1][i]);
        s[2][i] = maddf::<FUSED>(a[i], p[BLOCK + i], s[2][i]);
        s[3][i] = maddf::<FUSED>(a[BLOCK + i], p[i], s[3][i]);
    }
}

/// [`madd`] in f32 (the spectra products).
#[inline(always)]
fn maddf<const FUSED: bool>(x: f32, y: f32, acc: f32) -> f32 {
    if FUSED {
        x.mul_add(y, acc)
    } else {
        x * y + acc
    }
}

/// `x · y + acc`, fused where the kernel is compiled for FMA.
#[inline(always)]
fn madd<const FUSED: bool>(x: f64, y: f64, acc: f64) -> f64 {
    if FUSED {
        x.mul_add(y, acc)
    } else {
        x * y + acc
    }
}

/// One block of the half spectra of several rows of taps (`alpha`: `out.len() /
/// BLOCK_VALUES` rows of `tw.len() / BLOCK_VALUES` taps at samples 0, 1, …) from that block's
/// twiddles `tw` (`[tap][BLOCK_VALUES]`), one row's block after the other into `out`. Even
/// and odd taps sum apart (two dependency chains).
#[inline(always)]
fn taps_spectra<const FUSED: bool>(out: &mut [f32], alpha: &[f64], tw: &[f64]) {
    let (t, _) = tw.as_chunks::<BLOCK_VALUES>();
    let n_taps = t.len();
    let (out, _) = out.as_chunks_mut::<BLOCK_VALUES>();
    for (o, a) in out.iter_mut().zip(alpha.chunks_exact(n_taps)) {
        let mut even = [0.0f64; BLOCK_VALUES];
        let mut odd = [0.0f64; BLOCK_VALUES];
        for (pair, taps) in a.chunks(2).zip(t.chunks(2)) {
            for i in 0..BLOCK_VALUES {
                even[i] = madd::<FUSED>(pair[0], taps[0][i], even[i]);
            }
            if let (Some(&x), Some(tap)) = (pair.get(1), taps.get(1)) {
                for i in 0..BLOCK_VALUES {
                    odd[i] = madd::<FUSED>(x, tap[i], odd[i]);
                }
            }
        }
        for (x, (e, d)) in o.iter_mut().zip(even.iter().zip(&odd)) {
            *x = (e + d) as f32;
        }
    }
}

avx2_kernel!(taps_spectra_avx2 = taps_spectra(out: &mut [f32], alpha: &[f64], tw: &[f64]));

/// An image prepared for table 1 against many panoramas: its slot spectra are made once per
/// (slot count, FFT length) and shared by every panorama that uses that length.
pub struct Query {
    img: Grey,
    spectra: std::sync::Mutex<Vec<(usize, usize, std::sync::Arc<SlotSpectra>)>>,
}

impl std::fmt::Debug for Query {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Query").field("img", &self.img).finish()
    }
}

impl Clone for Query {
    fn clone(&self) -> Self {
        Query::new(self.img.clone())
    }
}

impl Query {
    /// Panics when `img.px.len() != img.w * img.h`.
    pub fn new(img: Grey) -> Query {
        check_grey(&img, "Query::new");
        Query {
            img,
            spectra: std::sync::Mutex::new(Vec::new()),
        }
    }

    pub fn image(&self) -> &Grey {
        &self.img
    }

    fn spectra(&self, slots: usize, l: usize) -> std::sync::Arc<SlotSpectra> {
        let find = |v: &Vec<(usize, usize, std::sync::Arc<SlotSpectra>)>| {
            v.iter()
                .find(|(s, ll, _)| *s == slots && *ll == l)
                .map(|(_, _, a)| a.clone())
        };
        if let Some(a) = find(&self.spectra.lock().unwrap_or_else(|e| e.into_inner())) {
            return a;
        }
        // Made outside the lock (two threads may both make it; the first one kept wins).
        let made = std::sync::Arc::new(SlotSpectra::new(&self.img, slots, l));
        let mut v = self.spectra.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(a) = find(&v) {
            return a;
        }
        v.push((slots, l, made.clone()));
        made
    }
}

/// Panoramas whose spectra products are made together, block by block of frequencies: an
/// image's slot spectra of one block (N_s · H · BLOCK complex values, 30 KB at 72x58) stay
/// in cache while that block of up to this many panoramas is multiplied with them, so the
/// image's spectra are read from memory once per batch instead of once per panorama.
pub const MAP_BATCH: usize = 8;

/// For each panorama `(p, row0)` of a batch, `spec[slot][f] = Σ_r conj(A_slot,r(f)) ·
/// P_row0+r(f)` for every live slot: block by block of frequencies, each panorama's rows of
/// the block against each slot's rows of that block (read in order), with four sums per
/// frequency (re·re, im·im, re·im, im·re) summed in f32, even and odd rows apart, so every
/// register's chain is one multiply-add per second row.
#[inline(always)]
fn spectra_product<const FUSED: bool>(
    specs: &mut [realfft::num_complex::Complex<f64>],
    q: &SlotSpectra,
    ps: &[(&RowSpectra, usize)],
) {
    let (h, nf) = (q.h, q.nf);
    let slots = q.zero_a.len();
    let rows = h * BLOCK_VALUES;
    // A last block of at most SCALAR_TAIL frequencies (576 = 2^6·9 columns: 289 = 36·8 + 1,
    // the Nyquist frequency alone) is summed lane by lane, not as a padded block.
    let tail = nf % BLOCK;
    let vector_blocks = if (1..=SCALAR_TAIL).contains(&tail) {
        nf / BLOCK
    } else {
        blocks(nf)
    };
    // The rows of panorama `j`'s block `b`, the order the loops below read them in.
    let chunk = |b: usize, j: usize| -> &[[f32; BLOCK_VALUES]] {
        let (p, row0) = ps[j];
        let o = (b * p.h + row0) * BLOCK_VALUES;
        p.blk[o..o + rows].as_chunks::<BLOCK_VALUES>().0
    };
    for b in vector_blocks..blocks(nf) {
        for (j, spec) in specs
            .chunks_exact_mut(slots * nf)
            .take(ps.len())
            .enumerate()
        {
            let pb = chunk(b, j);
            for n in (0..slots).filter(|&n| !q.zero_a[n]) {
                let o = (b * slots + n) * rows;
                let (ab, _) = q.blk[o..o + rows].as_chunks::<BLOCK_VALUES>();
                for i in 0..tail {
                    // The block's sums for lane i, in the same order.
                    let (mut rr, mut ii, mut ri, mut ir) = (0.0, 0.0, 0.0, 0.0);
                    for (a, p) in ab.iter().zip(pb) {
                        let (ar, ai) = (f64::from(a[i]), f64::from(a[BLOCK + i]));
                        let (pr, pi) = (f64::from(p[i]), f64::from(p[BLOCK + i]));
                        rr = madd::<FUSED>(ar, pr, rr);
                        ii = madd::<FUSED>(ai, pi, ii);
                        ri = madd::<FUSED>(ar, pi, ri);
                        ir = madd::<FUSED>(ai, pr, ir);
                    }
                    spec[n * nf + b * BLOCK + i] =
                        realfft::num_complex::Complex::new(rr + ii, ri - ir);
                }
            }
        }
    }
    let first_live = (0..slots).find(|&n| !q.zero_a[n]);
    for b in 0..vector_blocks {
        for (j, spec) in specs
            .chunks_exact_mut(slots * nf)
            .take(ps.len())
            .enumerate()
        {
            let pb = chunk(b, j);
            // The next chunk is asked for while this one is multiplied with the first slot:
            // a map larger than the caches streams its spectra from memory, 3.7 KB per
            // panorama and block at 72x58, and the next one is 137 KB away.
            let next = if j + 1 < ps.len() {
                Some(chunk(b, j + 1))
            } else if b + 1 < vector_blocks {
                Some(chunk(b + 1, 0))
            } else {
                None
            };
            for n in (0..slots).filter(|&n| !q.zero_a[n]) {
                let o = (b * slots + n) * rows;
                let (ab, _) = q.blk[o..o + rows].as_chunks::<BLOCK_VALUES>();
                let ahead = next.filter(|_| Some(n) == first_live);
                // Even and odd rows sum apart: eight independent chains of f32 multiply-adds,
                // each one register of eight frequencies.
                let mut even = [[0.0f32; BLOCK]; 4];
                let mut odd = [[0.0f32; BLOCK]; 4];
                let n_rows = ab.len().min(pb.len());
                let mut r = 0;
                while r < n_rows {
                    if let Some(c) = ahead {
                        // A block row is 64 bytes (real parts, imaginary parts).
                        for row in c.iter().skip(r).take(2) {
                            prefetch(&row[0]);
                        }
                    }
                    product_row::<FUSED>(&mut even, &ab[r], &pb[r]);
                    if r + 1 < n_rows {
                        product_row::<FUSED>(&mut odd, &ab[r + 1], &pb[r + 1]);
                    }
                    r += 2;
                }
                let sum = |k: usize| -> [f64; BLOCK] {
                    std::array::from_fn(|i| f64::from(even[k][i]) + f64::from(odd[k][i]))
                };
                let (rr, ii, ri, ir) = (sum(0), sum(1), sum(2), sum(3));
                let f0 = b * BLOCK;
                let out = &mut spec[n * nf + f0..n * nf + (f0 + BLOCK).min(nf)];
                for (i, z) in out.iter_mut().enumerate() {
                    *z = realfft::num_complex::Complex::new(rr[i] + ii[i], ri[i] - ir[i]);
                }
            }
        }
    }
}

/// Asks the CPU to bring the cache line holding `x` into its caches (a hint: no effect on
/// any value; nothing where the CPU has no such instruction).
#[inline(always)]
fn prefetch(x: &f32) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: the pointer comes from a reference; a prefetch reads nothing the program sees
    // and never faults.
    unsafe {
        std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(
            (x as *const f32).cast(),
        );
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = x;
}

avx2_kernel!(
    spectra_product_avx2 = spectra_product(
        specs: &mut [realfft::num_complex::Complex<f64>],
        q: &SlotSpectra,
        ps: &[(&RowSpectra, usize)]
    )
);

/// Whether this CPU runs the AVX2 + FMA kernel (checked once).
fn use_avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        static AVX2: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
        *AVX2.get_or_init(|| {
            std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
        })
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

thread_local! {
    /// [`cross_terms`]' buffer of a batch's spectra products, kept per thread for the next
    /// call (every value read is written first, so it needs no zeroing; allocating and
    /// zeroing it per panorama cost 6 % of a localization update).
    static PRODUCT_SCRATCH: std::cell::RefCell<Vec<realfft::num_complex::Complex<f64>>> =
        const { std::cell::RefCell::new(Vec::new()) };
}

/// Cross terms `cross[n][c] = Σ_{r,k} α_n[r][k] · P[row0 + r][(c + k) mod w]` for every slot
/// and panorama column, for each panorama `(p, row0, w)` of a batch (all of one FFT length),
/// through the spectra: per slot, Σ_r conj(A_nr) · P_r, then one inverse FFT.
/// `each(k, n, cross)` gets them panorama by panorama, slot by slot in order: `L ·
/// cross[n][c]` (not yet divided by the FFT length `L`) for `c < w`, `None` for a
/// zero-variance slot. `portable`: the kernel without AVX2/FMA even where the CPU has them
/// (the test of the two kernels).
fn cross_terms(
    q: &SlotSpectra,
    ps: &[(&RowSpectra, usize, usize)],
    portable: bool,
    mut each: impl FnMut(usize, usize, Option<&[f64]>),
) {
    let Some(&(first, ..)) = ps.first() else {
        return;
    };
    let (nf, l) = (q.nf, first.l);
    debug_assert!(ps.iter().all(|(p, ..)| p.l == l));
    let slots = q.zero_a.len();
    let zero = realfft::num_complex::Complex::new(0.0f64, 0.0);
    let mut specs = PRODUCT_SCRATCH.with(|s| s.take());
    // Every live slot's spectrum is written by the product; the others are never read.
    specs.resize(ps.len() * slots * nf, zero);
    let rows: Vec<(&RowSpectra, usize)> = ps.iter().map(|&(p, row0, _)| (p, row0)).collect();
    let avx2 = !portable && use_avx2();
    simd!(
        avx2,
        spectra_product_avx2 / spectra_product(&mut specs, q, &rows)
    );
    let plan = inverse_plan(l);
    let mut out = plan.make_output_vec();
    let mut fft_scratch = plan.make_scratch_vec();
    for (k, (spec, &(_, _, w))) in specs.chunks_exact_mut(slots * nf).zip(ps).enumerate() {
        for n in 0..slots {
            if q.zero_a[n] {
                each(k, n, None);
                continue;
            }
            let spectrum = &mut spec[n * nf..(n + 1) * nf];
            // The spectrum of a real signal: real at 0 and (even L) at L/2.
            spectrum[0].im = 0.0;
            if l % 2 == 0 {
                spectrum[nf - 1].im = 0.0;
            }
            plan.process_with_scratch(spectrum, &mut out, &mut fft_scratch)
                .expect("realfft: buffers made by the plan");
            each(k, n, Some(&out[..w]));
        }
    }
    PRODUCT_SCRATCH.with(|s| s.replace(specs));
}

/// Per panorama column `c`, the region of `W_slot` columns from `c` (wrapping) over one band
/// of rows: `1 / sqrt` of its sum of squared deviations, and whether it is zero-variance
/// ([`is_zero_variance`] over the region's pixels). They do not depend on the image, so a
/// panorama keeps them per (band, slot width).
struct Regions {
    inv_sd: Vec<f64>,
    zero: Vec<bool>,
}

/// Region statistics with their key: first row, rows, slot width.
type RegionsKeyed = (usize, usize, usize, std::sync::Arc<Regions>);

impl Regions {
    /// From the band's per-column means and sums of squared deviations (`h` rows), by the
    /// parallel-variance formula.
    fn new(col_mean: &[f64], col_ssd: &[f64], h: usize, w_slot: usize) -> Regions {
        let w = col_mean.len();
        let hf = h as f64;
        let ssd: Vec<f64> = (0..w)
            .map(|c| {
                let mut sum_mean = 0.0;
                for k in 0..w_slot {
                    sum_mean += col_mean[wrap(c + k, w)];
                }
                let region_mean = sum_mean / w_slot as f64;
                let mut ssd = 0.0;
                for k in 0..w_slot {
                    let j = wrap(c + k, w);
                    let d = col_mean[j] - region_mean;
                    ssd += col_ssd[j] + hf * d * d;
                }
                ssd
            })
            .collect();
        let inv_sd = ssd.iter().map(|s| 1.0 / s.sqrt()).collect();
        let zero = ssd
            .iter()
            .map(|&s| is_zero_variance(s, w_slot * h))
            .collect();
        Regions { inv_sd, zero }
    }
}

/// Table 1's first part of one image against one panorama, slot by slot: each column's
/// MATCH_SLOT and MATCH_VAL start at (no slot, 0) and see the slots in order with a strict
/// `>`, as in table 1.
struct SlotPasses {
    regions: std::sync::Arc<Regions>,
    /// Zero-variance columns including those whose region touches a still-black column
    /// (panorama building); `None`: `regions.zero`.
    touched: Option<Vec<bool>>,
    tables: MatchTables,
}

impl SlotPasses {
    /// Slot `n`'s pass: `scaled` = `s · cross[n][c]` for every column, `inv_sd_n` = `1 / (s ·
    /// √ssd_n)` (so the NCC is `scaled · inv_sd_n · 1/√ssd_b`); `None` for a zero-variance
    /// slot, whose VAL is 0.5 everywhere.
    fn pass(&mut self, n: usize, scaled: Option<&[f64]>, inv_sd_n: f64, avx2: bool) {
        let w_ref = self.tables.match_val.len();
        let zero_b = self.touched.as_deref().unwrap_or(&self.regions.zero);
        let (slot, val) = (
            &mut self.tables.match_slot[..],
            &mut self.tables.match_val[..],
        );
        match scaled {
            Some(row) => {
                let (row, inv_sd_b, zero_b) = (
                    &row[..w_ref],
                    &self.regions.inv_sd[..w_ref],
                    &zero_b[..w_ref],
                );
                simd!(
                    avx2,
                    slot_pass_avx2 / slot_pass(n, row, inv_sd_n, inv_sd_b, zero_b, slot, val)
                );
            }
            None => {
                for (s, v) in slot.iter_mut().zip(val.iter_mut()) {
                    let better = 0.5 > *v;
                    *s = if better { n } else { *s };
                    *v = if better { 0.5 } else { *v };
                }
            }
        }
    }
}

/// One live slot's pass of table 1's first part over every column: VAL of slot `n` (cross
/// terms `row` times `s`, `1/(s·√ssd)` of the slot, `1/√ssd` and zero-variance flags of each
/// column's region) replaces MATCH_VAL and MATCH_SLOT where it is strictly larger. VAL is
/// (row · inv_sd_n) · inv_sd_b, clamped and rescaled, with no fused operation, so both kernels
/// give the same bits.
#[inline(always)]
fn slot_pass<const FUSED: bool>(
    n: usize,
    row: &[f64],
    inv_sd_n: f64,
    inv_sd_b: &[f64],
    zero_b: &[bool],
    slot: &mut [usize],
    val: &mut [f64],
) {
    let columns = slot.iter_mut().zip(val.iter_mut());
    let inputs = row.iter().zip(inv_sd_b).zip(zero_b);
    for ((s, v), ((&x, &ib), &zb)) in columns.zip(inputs) {
        // Computed for every column, then selected: a conditional computation would be
        // vectorized with masked loads, which are slow on some CPUs (AMD Zen).
        let ncc = (x * inv_sd_n * ib).clamp(-1.0, 1.0);
        let value = if zb { 0.5 } else { (1.0 + ncc) / 2.0 };
        // Selects, not branches (the best slot changes unpredictably).
        let better = value > *v;
        *s = if better { n } else { *s };
        *v = if better { value } else { *v };
    }
}

avx2_kernel!(
    slot_pass_avx2 = slot_pass(
        n: usize,
        row: &[f64],
        inv_sd_n: f64,
        inv_sd_b: &[f64],
        zero_b: &[bool],
        slot: &mut [usize],
        val: &mut [f64]
    )
);

/// A panorama prepared for fast matching against many images.
pub struct Panorama {
    img: Grey,
    /// Row-major, `img.px − offset` in f64 (`w` per row; the offset, the image mean, is for
    /// conditioning and cancels in every NCC).
    rows: Vec<f64>,
    /// The rows' half spectra, at `fft_len(w, PLANNED_SLOT_W)` and at any longer length a
    /// wider slot needed, shortest first.
    spectra: std::sync::Mutex<Vec<std::sync::Arc<RowSpectra>>>,
    /// Region statistics per (first row, rows, slot width), made on first use.
    regions: std::sync::Mutex<Vec<RegionsKeyed>>,
}

impl Panorama {
    /// Prepare `img` (panics when `img.px.len() != img.w * img.h`).
    pub fn new(img: Grey) -> Self {
        check_grey(&img, "Panorama::new");
        let (w, h) = (img.w, img.h);
        let offset = if img.px.is_empty() {
            0.0
        } else {
            img.px.iter().map(|&p| f64::from(p)).sum::<f64>() / img.px.len() as f64
        };
        let rows: Vec<f64> = img.px.iter().map(|&p| f64::from(p) - offset).collect();
        let spectra = if w == 0 {
            Vec::new()
        } else {
            let l = fft_len(w, PLANNED_SLOT_W);
            vec![std::sync::Arc::new(RowSpectra::new(&rows, w, h, l))]
        };
        Panorama {
            img,
            rows,
            spectra: std::sync::Mutex::new(spectra),
            regions: std::sync::Mutex::new(Vec::new()),
        }
    }

    /// Panorama width W_ref (columns).
    pub fn width(&self) -> usize {
        self.img.w
    }

    /// Panorama height (rows).
    pub fn height(&self) -> usize {
        self.img.h
    }

    /// The panorama as given to [`Panorama::new`].
    pub fn image(&self) -> &Grey {
        &self.img
    }

    /// Table 1 without the black rule, fast: same `best_match` (to about 1e-8, see the
    /// module notes) and `col`
    /// as `ima_reference(new, self.image() restricted to rows [row0, row0 + new.h), slots,
    /// false)`. Requires row0 + new.h <= height.
    ///
    /// Also requires `new.w / slots <= width` (both preconditions panic with a message).
    /// Against many panoramas, [`Panorama::ima_query`] makes the image's spectra once.
    pub fn ima(&self, new: &Grey, row0: usize, slots: usize) -> ImaOutput {
        self.ima_query(&Query::new(new.clone()), row0, slots)
    }

    /// [`Panorama::ima`] of a prepared image.
    pub fn ima_query(&self, q: &Query, row0: usize, slots: usize) -> ImaOutput {
        match self.tables(q, row0, slots, None, false) {
            Some(t) => {
                let sums = t.sums(false);
                t.best(&sums, |_| true)
            }
            None => NO_MATCH,
        }
    }

    /// The rows' half spectra at the shortest kept FFT length that holds the wrap of
    /// `w_slot`-column slots; a length made for this slot width and kept when none does.
    /// Requires `1 <= w_slot <= width`.
    fn row_spectra(&self, w_slot: usize) -> std::sync::Arc<RowSpectra> {
        let w = self.img.w;
        let need = w + w_slot - 1;
        let mut kept = self.spectra.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(sp) = kept.iter().find(|sp| sp.l >= need) {
            return sp.clone();
        }
        let made = std::sync::Arc::new(RowSpectra::new(
            &self.rows,
            w,
            self.img.h,
            fft_len(w, w_slot),
        ));
        kept.push(made.clone());
        kept.sort_by_key(|sp| sp.l);
        made
    }

    /// Region statistics of rows `[row0, row0 + h)` for slots of `w_slot` columns (cached).
    fn regions(&self, row0: usize, h: usize, w_slot: usize) -> std::sync::Arc<Regions> {
        let mut v = self.regions.lock().unwrap_or_else(|e| e.into_inner());
        if let Some((.., b)) = v
            .iter()
            .find(|(r, hh, ws, _)| (*r, *hh, *ws) == (row0, h, w_slot))
        {
            return b.clone();
        }
        let w = self.img.w;
        let (col_mean, col_ssd) = column_stats(&self.rows, w, w, row0, h);
        let b = std::sync::Arc::new(Regions::new(&col_mean, &col_ssd, h, w_slot));
        v.push((row0, h, w_slot, b.clone()));
        b
    }

    /// Table 1's first part against rows `[row0, row0 + new.h)`; `None` when degenerate.
    /// `empty`: per panorama column, "still black" (panorama building); a region touching
    /// such a column counts as zero-variance (VAL = 0.5 for every slot). `portable`: see
    /// [`cross_terms`].
    fn tables(
        &self,
        q: &Query,
        row0: usize,
        slots: usize,
        empty: Option<&[bool]>,
        portable: bool,
    ) -> Option<MatchTables> {
        tables_all(&[(self, row0)], q, slots, empty, portable)
            .pop()
            .flatten()
    }

    /// Table 1's first part against rows `[row0, row0 + a.h)`, to be given the cross terms
    /// of every slot in order ([`SlotPasses::pass`]). `empty`: see [`Panorama::tables`].
    fn slot_passes(
        &self,
        a: &SlotSpectra,
        row0: usize,
        slots: usize,
        empty: Option<&[bool]>,
    ) -> SlotPasses {
        let (w_ref, w_slot) = (self.img.w, a.w_slot);
        let regions = self.regions(row0, a.h, w_slot);
        let touched = empty.map(|e| {
            (0..w_ref)
                .map(|c| regions.zero[c] || (0..w_slot).any(|k| e[wrap(c + k, w_ref)]))
                .collect()
        });
        SlotPasses {
            regions,
            touched,
            tables: MatchTables {
                match_slot: vec![NO_SLOT; w_ref],
                match_val: vec![0.0f64; w_ref],
                w_slot,
                slots,
            },
        }
    }

    /// Table 2's result from its comparisons: `zoom_out` with the shrunk image's column
    /// (put back here for the unzoomed image). Ties keep the earlier comparison.
    fn zoom_parts(
        &self,
        z: &Zoomed,
        plain: ImaOutput,
        zoom_in: Option<ImaOutput>,
        zoom_out: Option<ImaOutput>,
    ) -> ZoomParts {
        let mut best = ZoomOutput {
            best_match: plain.best_match,
            col: plain.col,
            zoom: Zoom::None,
        };
        if let Some(r) = zoom_in.filter(|r| r.best_match > best.best_match) {
            best = ZoomOutput {
                best_match: r.best_match,
                col: r.col,
                zoom: Zoom::In,
            };
        }
        let zoom_out = zoom_out.zip(z.zoom_out.as_ref()).map(|(r, zout)| {
            let (zw, w) = (zout.image().w, z.plain.image().w);
            let w_ref = self.img.w;
            let shifted = r.col as f64 + zw as f64 / 2.0 - w as f64 / 2.0;
            let col = (shifted.rem_euclid(w_ref as f64).round() as usize) % w_ref.max(1);
            ImaOutput {
                best_match: r.best_match,
                col,
            }
        });
        if let Some(r) = zoom_out.filter(|r| r.best_match > best.best_match) {
            best = ZoomOutput {
                best_match: r.best_match,
                col: r.col,
                zoom: Zoom::Out,
            };
        }
        ZoomParts {
            plain,
            zoom_in,
            zoom_out,
            best,
        }
    }

    /// Table 2: plain, zoomed in by `rho_in`, zoomed out by `rho_out(rho_in)` (compared
    /// against the panorama's central rows of the shrunk image's height); the maximum.
    /// `rho_in` <= 1 means no zoom (the plain comparison only).
    ///
    /// The plain and zoomed-in images are compared against the central `new.h` rows too
    /// (all rows when `new.h == height`, which is the usual case). Requires
    /// `new.h <= height` (panics otherwise). Ties keep the earlier comparison.
    pub fn ima_zoom(&self, new: &Grey, slots: usize, rho_in: f64) -> ZoomOutput {
        self.ima_zoomed(&Zoomed::new(new, rho_in), slots).best
    }

    /// Table 2 on an image zoomed once for every panorama ([`Zoomed`]), with each
    /// comparison's own result (the zoom-out's column put back for the unzoomed image).
    /// Against a whole map, [`ima_zoomed_all`] shares the image's spectra between panoramas.
    pub fn ima_zoomed(&self, z: &Zoomed, slots: usize) -> ZoomParts {
        zoomed_batch(&[self], z, slots)
            .pop()
            .expect("one result per panorama")
    }
}

/// Table 1's first part of one prepared image against several panoramas `(panorama,
/// row0)`, one result per panorama (`None` when degenerate; the preconditions of
/// [`Panorama::ima`] panic as there). Panoramas of one FFT length are multiplied with the
/// image's spectra [`MAP_BATCH`] at a time.
fn tables_all(
    panos: &[(&Panorama, usize)],
    q: &Query,
    slots: usize,
    empty: Option<&[bool]>,
    portable: bool,
) -> Vec<Option<MatchTables>> {
    let new = &q.img;
    let h = new.h;
    let w_slot = new.w.checked_div(slots).unwrap_or(0);
    let mut live = Vec::new();
    for (k, &(p, row0)) in panos.iter().enumerate() {
        let (w_ref, hh) = (p.img.w, p.img.h);
        assert!(
            row0 + h <= hh,
            "Panorama::ima: rows {row0}..{} lie outside the panorama's {hh} rows",
            row0 + h
        );
        if slots == 0 || w_ref == 0 || h == 0 || w_slot == 0 {
            continue;
        }
        assert!(
            w_slot <= w_ref,
            "Panorama::ima: slot width {w_slot} exceeds the panorama width {w_ref}"
        );
        live.push(k);
    }
    // Cross terms, all slots × all columns: cross[n][c] = Σ_{r,k} (a − ā)[r][k] ·
    // (P − offset)[row0 + r][c + k] = Σ (a − ā)(b − b̄), since Σ (a − ā) = 0. A slot wider
    // than the kept spectra allow makes that panorama's spectra at a longer length once.
    let mut groups: Vec<LengthGroup> = Vec::new();
    for &k in &live {
        let spectra = panos[k].0.row_spectra(w_slot);
        match groups.iter_mut().find(|(l, _)| *l == spectra.l) {
            Some((_, g)) => g.push((k, spectra)),
            None => groups.push((spectra.l, vec![(k, spectra)])),
        }
    }
    let mut out: Vec<Option<MatchTables>> = (0..panos.len()).map(|_| None).collect();
    for (l, members) in &groups {
        let a = q.spectra(slots, *l);
        debug_assert_eq!((a.w_slot, a.h), (w_slot, h));
        // The inverse FFT's 1/L goes with the slot's 1/√ssd.
        let inv_sd_a: Vec<f64> = a
            .ssd_a
            .iter()
            .map(|s| 1.0 / (*l as f64 * s.sqrt()))
            .collect();
        let avx2 = !portable && use_avx2();
        for batch in members.chunks(MAP_BATCH) {
            let ps: Vec<(&RowSpectra, usize, usize)> = batch
                .iter()
                .map(|(k, sp)| (&**sp, panos[*k].1, panos[*k].0.img.w))
                .collect();
            let mut passes: Vec<SlotPasses> = batch
                .iter()
                .map(|&(k, _)| panos[k].0.slot_passes(&a, panos[k].1, slots, empty))
                .collect();
            cross_terms(&a, &ps, portable, |j, n, raw| {
                passes[j].pass(n, raw, inv_sd_a[n], avx2);
            });
            for (&(k, _), done) in batch.iter().zip(passes) {
                out[k] = Some(done.tables);
            }
        }
    }
    out
}

/// Panoramas (their index, their row spectra) of one FFT length.
type LengthGroup = (usize, Vec<(usize, std::sync::Arc<RowSpectra>)>);

/// [`Panorama::ima_query`] against several panoramas `(panorama, row0)` at once.
pub fn ima_query_all(panos: &[(&Panorama, usize)], q: &Query, slots: usize) -> Vec<ImaOutput> {
    tables_all(panos, q, slots, None, false)
        .into_iter()
        .map(|t| match t {
            Some(t) => {
                let sums = t.sums(false);
                t.best(&sums, |_| true)
            }
            None => NO_MATCH,
        })
        .collect()
}

/// [`Panorama::ima_zoomed`] against every panorama of a map, in parallel batches of up to
/// [`MAP_BATCH`] panoramas (fewer when that leaves a thread idle): the same results, with
/// each image's spectra read once per batch.
pub fn ima_zoomed_all(panos: &[&Panorama], z: &Zoomed, slots: usize) -> Vec<ZoomParts> {
    use rayon::prelude::*;
    let per = panos
        .len()
        .div_ceil(rayon::current_num_threads().max(1))
        .clamp(1, MAP_BATCH);
    panos
        .par_chunks(per)
        .flat_map_iter(|batch| zoomed_batch(batch, z, slots))
        .collect()
}

/// Table 2 against a batch of panoramas: the plain and zoomed-in images against each
/// panorama's central `new.h` rows, the zoomed-out one against its central rows of the shrunk
/// height (where it fits).
fn zoomed_batch(panos: &[&Panorama], z: &Zoomed, slots: usize) -> Vec<ZoomParts> {
    let new = z.plain.image();
    for p in panos {
        assert!(
            new.h <= p.img.h,
            "Panorama::ima_zoom: the image ({} rows) is taller than the panorama ({} rows)",
            new.h,
            p.img.h
        );
    }
    let central = |h: usize| -> Vec<(&Panorama, usize)> {
        panos.iter().map(|&p| (p, (p.img.h - h) / 2)).collect()
    };
    let rows = central(new.h);
    let plain = ima_query_all(&rows, &z.plain, slots);
    let zoom_in = z.zoom_in.as_ref().map(|q| ima_query_all(&rows, q, slots));
    let mut zoom_out: Vec<Option<ImaOutput>> = vec![None; panos.len()];
    if let Some(zout) = &z.zoom_out {
        let (zw, zh) = (zout.image().w, zout.image().h);
        let fit: Vec<usize> = (0..panos.len())
            .filter(|&k| zw <= new.w && zh <= panos[k].img.h)
            .collect();
        let rows: Vec<(&Panorama, usize)> = fit
            .iter()
            .map(|&k| (panos[k], (panos[k].img.h - zh) / 2))
            .collect();
        for (&k, r) in fit.iter().zip(ima_query_all(&rows, zout, slots)) {
            zoom_out[k] = Some(r);
        }
    }
    panos
        .iter()
        .enumerate()
        .map(|(k, p)| p.zoom_parts(z, plain[k], zoom_in.as_ref().map(|v| v[k]), zoom_out[k]))
        .collect()
}

/// A new image with its zoomed-in and zoomed-out versions (table 2), made once and compared
/// with every panorama (each prepared as a [`Query`], so its spectra are made once too).
#[derive(Debug, Clone)]
pub struct Zoomed {
    pub plain: Query,
    pub zoom_in: Option<Query>,
    pub zoom_out: Option<Query>,
}

impl Zoomed {
    /// `rho_in` <= 1 (or not finite): the plain image only.
    pub fn new(new: &Grey, rho_in: f64) -> Zoomed {
        let on = rho_in.is_finite() && rho_in > 1.0;
        Zoomed {
            plain: Query::new(new.clone()),
            zoom_in: on.then(|| Query::new(zoom(new, rho_in))),
            zoom_out: on.then(|| Query::new(zoom(new, rho_out(rho_in)))),
        }
    }
}

/// Each comparison of table 2 and the best of them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ZoomParts {
    pub plain: ImaOutput,
    pub zoom_in: Option<ImaOutput>,
    /// Its column is the unzoomed image's (as [`ZoomOutput::col`]).
    pub zoom_out: Option<ImaOutput>,
    pub best: ZoomOutput,
}

/// Equation 4: the zoom-out factor that gives the same virtual shift as `rho_in`.
pub fn rho_out(rho_in: f64) -> f64 {
    rho_in / (2.0 * rho_in - 1.0)
}

/// Equation 3: the virtual shift of a zoom `rho` for a scene at depth `depth_m`.
pub fn virtual_shift_m(rho: f64, depth_m: f64) -> f64 {
    depth_m * (1.0 - 1.0 / rho)
}

/// Bilinear sample at (x, y) in pixel-centre coordinates, clamped to the image.
fn bilinear(img: &Grey, x: f64, y: f64) -> f32 {
    let xc = x.clamp(0.0, (img.w - 1) as f64);
    let yc = y.clamp(0.0, (img.h - 1) as f64);
    let (x0, y0) = (xc.floor() as usize, yc.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(img.w - 1), (y0 + 1).min(img.h - 1));
    let (fx, fy) = (xc - x0 as f64, yc - y0 as f64);
    let p = |r: usize, c: usize| f64::from(img.px[r * img.w + c]);
    let top = p(y0, x0) * (1.0 - fx) + p(y0, x1) * fx;
    let bottom = p(y1, x0) * (1.0 - fx) + p(y1, x1) * fx;
    (top * (1.0 - fy) + bottom * fy) as f32
}

/// Digital zoom by bilinear interpolation about the image centre. `rho > 1`: enlarged, the
/// centre w × h kept (same size). `rho < 1`: shrunk to round(w·rho) × round(h·rho).
///
/// Output pixel centres map to input coordinates `centre_in + (p − centre_out) / rho`
/// (samples outside are clamped to the border). `rho == 1`, a non-positive or non-finite
/// `rho`, an empty image or one with `px.len() != w * h` is returned unchanged.
pub fn zoom(img: &Grey, rho: f64) -> Grey {
    if !(rho.is_finite() && rho > 0.0) || rho == 1.0 || img.px.len() != img.w * img.h {
        return img.clone();
    }
    if img.w == 0 || img.h == 0 {
        return img.clone();
    }
    let (ow, oh) = if rho > 1.0 {
        (img.w, img.h)
    } else {
        (
            (img.w as f64 * rho).round() as usize,
            (img.h as f64 * rho).round() as usize,
        )
    };
    let (cx_in, cy_in) = ((img.w as f64 - 1.0) / 2.0, (img.h as f64 - 1.0) / 2.0);
    let (cx_out, cy_out) = ((ow as f64 - 1.0) / 2.0, (oh as f64 - 1.0) / 2.0);
    let mut px = Vec::with_capacity(ow * oh);
    for y in 0..oh {
        let sy = cy_in + (y as f64 - cy_out) / rho;
        for x in 0..ow {
            let sx = cx_in + (x as f64 - cx_out) / rho;
            px.push(bilinear(img, sx, sy));
        }
    }
    Grey { w: ow, h: oh, px }
}

/// Equation 1, 0-based: the clockwise angle (rad, in [0, 2π)) of the camera from the
/// panorama's zero direction when the image's left edge matches at `col`.
/// (`panorama_w == 0` gives 0.)
pub fn compass_rad(col: usize, panorama_w: usize) -> f64 {
    if panorama_w == 0 {
        return 0.0;
    }
    let a = std::f64::consts::TAU * (col % panorama_w) as f64 / panorama_w as f64;
    if a >= std::f64::consts::TAU {
        0.0
    } else {
        a
    }
}

/// Section 3.2: build a panorama of width `width` from snapshots taken in a clockwise turn,
/// in order. The first goes at column 0; each next one is matched with the black rule
/// against the panorama so far and written where it matches (only its columns that are still
/// black are filled... see the module docs of your implementation). Returns the panorama and
/// the column each snapshot went to; an error (text) when a snapshot has another size than
/// the first, or the snapshots do not fill the panorama.
///
/// Also an error: no snapshots, an empty first snapshot, one wider than `width`, a
/// malformed one (`px.len() != w * h`), or fewer than one column per slot.
pub fn build_panorama(
    snapshots: &[Grey],
    width: usize,
    slots: usize,
) -> Result<(Grey, Vec<usize>), String> {
    let first = snapshots.first().ok_or("build_panorama: no snapshots")?;
    let (sw, sh) = (first.w, first.h);
    if sw == 0 || sh == 0 {
        return Err(format!(
            "build_panorama: empty first snapshot ({sw} × {sh})"
        ));
    }
    if sw > width {
        return Err(format!(
            "build_panorama: snapshots are {sw} wide, wider than the panorama ({width})"
        ));
    }
    if slots == 0 || sw / slots == 0 {
        return Err(format!(
            "build_panorama: {slots} slots do not fit a {sw}-wide snapshot"
        ));
    }
    for (i, s) in snapshots.iter().enumerate() {
        if s.w != sw || s.h != sh {
            return Err(format!(
                "build_panorama: snapshot {i} is {} × {}, the first is {sw} × {sh}",
                s.w, s.h
            ));
        }
        if s.px.len() != sw * sh {
            return Err(format!(
                "build_panorama: snapshot {i} has {} pixels, not {sw} × {sh}",
                s.px.len()
            ));
        }
    }

    let mut pano = Grey {
        w: width,
        h: sh,
        px: vec![0.0; width * sh],
    };
    let mut filled = vec![false; width];
    let write = |pano: &mut Grey, filled: &mut [bool], snap: &Grey, col: usize| {
        for k in 0..sw {
            let pc = (col + k) % width;
            if !filled[pc] {
                for r in 0..sh {
                    pano.px[r * width + pc] = snap.px[r * sw + k];
                }
                filled[pc] = true;
            }
        }
    };
    write(&mut pano, &mut filled, first, 0);
    let mut cols = vec![0];
    for snap in &snapshots[1..] {
        let prepared = Panorama::new(pano);
        let empty: Vec<bool> = filled.iter().map(|&f| !f).collect();
        let col = match prepared.tables(&Query::new(snap.clone()), 0, slots, Some(&empty), false) {
            Some(t) => {
                let sums = t.sums(true);
                let on_filled = t.best(&sums, |c| filled[c]);
                if on_filled.best_match > 0.0 {
                    on_filled.col
                } else {
                    t.best(&sums, |_| true).col
                }
            }
            None => 0,
        };
        pano = prepared.img;
        write(&mut pano, &mut filled, snap, col);
        cols.push(col);
    }
    let black = filled.iter().filter(|&&f| !f).count();
    if black > 0 {
        return Err(format!(
            "build_panorama: {black} of {width} columns are still black"
        ));
    }
    Ok((pano, cols))
}

/// The column shift from each snapshot to the next of a clockwise turn, the last to the
/// first included (so the shifts sum to the panorama's width: the turn closes on itself).
/// Each shift maximises the NCC of the two images' overlap (`a[:, d..w]` against
/// `b[:, 0..w − d]`), with at least a sixth of the width overlapping. fieldcal's addition
/// to section 3.2: the panorama width and a placement that does not depend on the black-zone
/// rule. Errors: fewer than two snapshots, or of different sizes.
pub fn register_pairwise(snapshots: &[Grey]) -> Result<Vec<usize>, String> {
    let w = snapshots.first().map_or(0, |s| s.w);
    register_pairwise_in(snapshots, 1, w - w / 6)
}

/// [`register_pairwise`] with each shift searched in `[d_min, d_max]` only (a node whose
/// views have few features, registered with the step the other nodes show).
pub fn register_pairwise_in(
    snapshots: &[Grey],
    d_min: usize,
    d_max: usize,
) -> Result<Vec<usize>, String> {
    if snapshots.len() < 2 {
        return Err(format!(
            "a panorama needs at least 2 snapshots, has {}",
            snapshots.len()
        ));
    }
    let (w, h) = (snapshots[0].w, snapshots[0].h);
    if w < 8 || h == 0 {
        return Err(format!("snapshots of {w} × {h} are too small to register"));
    }
    for (i, s) in snapshots.iter().enumerate() {
        if s.w != w || s.h != h || s.px.len() != w * h {
            return Err(format!(
                "snapshot {i} is {} × {}, the first is {w} × {h}",
                s.w, s.h
            ));
        }
    }
    let n = snapshots.len();
    let ncc = |a: &Grey, b: &Grey, d: usize| -> f64 {
        let ow = w - d;
        let cnt = (ow * h) as f64;
        let (mut sa, mut sb) = (0.0f64, 0.0f64);
        for r in 0..h {
            for k in 0..ow {
                sa += a.px[r * w + d + k] as f64;
                sb += b.px[r * w + k] as f64;
            }
        }
        let (ma, mb) = (sa / cnt, sb / cnt);
        let (mut ab, mut aa, mut bb) = (0.0f64, 0.0f64, 0.0f64);
        for r in 0..h {
            for k in 0..ow {
                let x = a.px[r * w + d + k] as f64 - ma;
                let y = b.px[r * w + k] as f64 - mb;
                ab += x * y;
                aa += x * x;
                bb += y * y;
            }
        }
        if aa < 1e-6 * cnt || bb < 1e-6 * cnt {
            0.0
        } else {
            ab / (aa * bb).sqrt()
        }
    };
    let max_d = d_max.min(w - 1);
    let min_d = d_min.clamp(1, max_d);
    Ok((0..n)
        .map(|i| {
            let (a, b) = (&snapshots[i], &snapshots[(i + 1) % n]);
            (min_d..=max_d)
                .map(|d| (d, ncc(a, b, d)))
                .fold(
                    (1, f64::NEG_INFINITY),
                    |best, x| if x.1 > best.1 { x } else { best },
                )
                .0
        })
        .collect())
}

/// A panorama from snapshots at given columns (each writes its still-black columns, in
/// order, wrapping), as [`build_panorama`] writes them. Errors: sizes differ, or columns
/// stay black.
pub fn place_snapshots(snapshots: &[Grey], cols: &[usize], width: usize) -> Result<Grey, String> {
    let first = snapshots.first().ok_or("no snapshots")?;
    let (sw, sh) = (first.w, first.h);
    if cols.len() != snapshots.len() || sw > width {
        return Err(format!(
            "{} snapshots {sw} wide for {} columns of a {width}-wide panorama",
            snapshots.len(),
            cols.len()
        ));
    }
    let mut pano = Grey {
        w: width,
        h: sh,
        px: vec![0.0; width * sh],
    };
    let mut filled = vec![false; width];
    for (i, (snap, &col)) in snapshots.iter().zip(cols).enumerate() {
        if snap.w != sw || snap.h != sh || snap.px.len() != sw * sh {
            return Err(format!(
                "snapshot {i} is {} × {}, the first is {sw} × {sh}",
                snap.w, snap.h
            ));
        }
        for k in 0..sw {
            let pc = (col + k) % width;
            if !filled[pc] {
                for r in 0..sh {
                    pano.px[r * width + pc] = snap.px[r * sw + k];
                }
                filled[pc] = true;
            }
        }
    }
    let black = filled.iter().filter(|&&f| !f).count();
    if black > 0 {
        return Err(format!("{black} of {width} columns are still black"));
    }
    Ok(pano)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// A smooth random image: a few sinusoids (periodic in x over `w`) plus wrapping
    /// rectangles, clamped to 0..=255.
    fn smooth_image(rng: &mut ChaCha8Rng, w: usize, h: usize) -> Grey {
        let mut px = vec![128.0f64; w * h];
        for _ in 0..6 {
            let kx = rng.gen_range(1..=(w / 12).max(2)) as f64;
            let ky = rng.gen_range(0.0..2.5);
            let amp = rng.gen_range(10.0..30.0);
            let phase = rng.gen_range(0.0..std::f64::consts::TAU);
            for r in 0..h {
                for c in 0..w {
                    let t = kx * c as f64 / w as f64 + ky * r as f64 / h as f64;
                    px[r * w + c] += amp * (std::f64::consts::TAU * t + phase).sin();
                }
            }
        }
        for _ in 0..(w / 16).max(4) {
            let (rw, rh) = (rng.gen_range(3..(w / 6).max(4)), rng.gen_range(3..h.max(4)));
            let (c0, r0) = (rng.gen_range(0..w), rng.gen_range(0..h));
            let add = rng.gen_range(-40.0..40.0);
            for r in r0..(r0 + rh).min(h) {
                for c in c0..c0 + rw {
                    px[r * w + c % w] += add;
                }
            }
        }
        Grey {
            w,
            h,
            px: px.iter().map(|&p| p.clamp(0.0, 255.0) as f32).collect(),
        }
    }

    /// Columns `[col, col + w)` (wrapping) of `img`, rows `[row0, row0 + h)`.
    fn cut(img: &Grey, col: usize, w: usize, row0: usize, h: usize) -> Grey {
        let mut px = Vec::with_capacity(w * h);
        for r in row0..row0 + h {
            for k in 0..w {
                px.push(img.px[r * img.w + (col + k) % img.w]);
            }
        }
        Grey { w, h, px }
    }

    fn add_noise(rng: &mut ChaCha8Rng, img: &mut Grey, amp: f32) {
        for p in &mut img.px {
            *p = (*p + rng.gen_range(-amp..amp)).clamp(0.0, 255.0);
        }
    }

    /// The fast path's spectra products run in f32 (its sums of 58 rows agree with the f64
    /// reference to about 1e-8 in BEST_MATCH, which lies in [0, 1]; 7.5e-9 at most over the
    /// random pairs below): 1e-6 leaves a margin of 100, and COL must be the same.
    const SAME_BEST_MATCH: f64 = 1e-6;

    fn assert_same(fast: ImaOutput, reference: ImaOutput, what: &str) {
        let tol = SAME_BEST_MATCH;
        assert!(
            (fast.best_match - reference.best_match).abs() <= tol,
            "{what}: best_match fast {} vs reference {}",
            fast.best_match,
            reference.best_match
        );
        assert_eq!(fast.col, reference.col, "{what}: col");
    }

    fn circular_distance(a: usize, b: usize, w: usize) -> usize {
        let d = a.abs_diff(b) % w;
        d.min(w - d)
    }

    #[test]
    fn fast_equals_reference_on_random_images() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        // (new w, h, panorama w, slots): includes a width that is not a multiple of slots.
        let mut worst = 0.0f64;
        for &(nw, h, pw, slots) in &[(72, 58, 576, 8), (43, 20, 150, 5), (30, 17, 31, 3)] {
            for trial in 0..12 {
                let new = smooth_image(&mut rng, nw, h);
                let pano = smooth_image(&mut rng, pw, h);
                let fast = Panorama::new(pano.clone()).ima(&new, 0, slots);
                let reference = ima_reference(&new, &pano, slots, false);
                worst = worst.max((fast.best_match - reference.best_match).abs());
                assert_same(fast, reference, &format!("{nw}×{h} vs {pw}, trial {trial}"));
                assert!(fast.best_match > 0.0 && fast.best_match <= 1.0);
            }
        }
        eprintln!("largest |BEST_MATCH fast - reference| over 36 pairs: {worst:.2e}");
    }

    #[test]
    fn fast_equals_reference_with_black_zone() {
        // Zero-variance regions give exactly 0.5 in both implementations.
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        let mut pano = smooth_image(&mut rng, 200, 24);
        for r in 0..24 {
            for c in 60..140 {
                pano.px[r * 200 + c] = 0.0;
            }
        }
        let mut new = cut(&pano, 30, 48, 0, 24);
        add_noise(&mut rng, &mut new, 2.0);
        let fast = Panorama::new(pano.clone()).ima(&new, 0, 6);
        let reference = ima_reference(&new, &pano, 6, false);
        assert_same(fast, reference, "black zone");
    }

    #[test]
    fn fast_equals_reference_next_to_a_nearly_flat_zone() {
        // f32 products err in proportion to the panorama row's spread over the region's: a
        // wall of nearly one grey (SD about 0.5) in a textured panorama is the hard case short
        // of exact zero variance. Images cut across its edge and inside it.
        let mut rng = ChaCha8Rng::seed_from_u64(24);
        let mut pano = smooth_image(&mut rng, 576, 58);
        for r in 0..58 {
            for c in 200..330 {
                pano.px[r * 576 + c] = 120.0 + rng.gen_range(-0.9f32..0.9);
            }
        }
        let prepared = Panorama::new(pano.clone());
        let mut worst = 0.0f64;
        for col in [150, 180, 220, 250, 290] {
            let mut new = cut(&pano, col, 72, 0, 58);
            add_noise(&mut rng, &mut new, 0.5);
            let fast = prepared.ima(&new, 0, 8);
            let reference = ima_reference(&new, &pano, 8, false);
            worst = worst.max((fast.best_match - reference.best_match).abs());
            assert!(
                (fast.best_match - reference.best_match).abs() < 1e-5,
                "cut at {col}: {} vs {}",
                fast.best_match,
                reference.best_match
            );
            assert_eq!(fast.col, reference.col, "cut at {col}");
        }
        eprintln!("next to a nearly flat zone: largest |BEST_MATCH fast - reference| {worst:.2e}");
    }

    #[test]
    fn cut_image_is_found_at_its_column() {
        let mut rng = ChaCha8Rng::seed_from_u64(13);
        let pano = smooth_image(&mut rng, 576, 58);
        let prepared = Panorama::new(pano.clone());
        // A random column, and one whose cut wraps around the right edge.
        for col in [rng.gen_range(0..576), 540] {
            let mut new = cut(&pano, col, 72, 0, 58);
            add_noise(&mut rng, &mut new, 3.0);
            let fast = prepared.ima(&new, 0, 8);
            let reference = ima_reference(&new, &pano, 8, false);
            assert_same(fast, reference, &format!("cut at {col}"));
            assert_eq!(fast.col, col);
            assert!(fast.best_match > 0.95, "match {}", fast.best_match);
        }
    }

    #[test]
    fn banded_fast_equals_reference() {
        let mut rng = ChaCha8Rng::seed_from_u64(14);
        let pano = smooth_image(&mut rng, 300, 40);
        let prepared = Panorama::new(pano.clone());
        let (row0, h) = (7, 25);
        let band = cut(&pano, 0, 300, row0, h);
        // A cut of the band (found) and an unrelated image (random match).
        let mut found = cut(&pano, 123, 50, row0, h);
        add_noise(&mut rng, &mut found, 2.0);
        let unrelated = smooth_image(&mut rng, 50, h);
        for (new, what) in [(&found, "cut"), (&unrelated, "unrelated")] {
            let fast = prepared.ima(new, row0, 5);
            let reference = ima_reference(new, &band, 5, false);
            assert_same(fast, reference, what);
        }
        let fast = prepared.ima(&found, row0, 5);
        assert_eq!(fast.col, 123);
        assert!(fast.best_match > 0.95);
        // The same band at the wrong rows matches worse.
        assert!(prepared.ima(&found, 0, 5).best_match < fast.best_match);
    }

    #[test]
    fn fft_length_is_the_smallest_smooth_length_that_holds_the_wrap() {
        let smooth = |mut n: usize| {
            for p in [2, 3, 5] {
                while n.is_multiple_of(p) {
                    n /= p;
                }
            }
            n == 1
        };
        for (w, w_slot) in [(576, 9), (575, 17), (31, 10), (1, 1), (700, 60), (97, 1)] {
            let l = fft_len(w, w_slot);
            let need = w + w_slot - 1;
            assert!(l >= need && smooth(l), "w {w}, slot {w_slot}: {l}");
            assert!(
                (need.max(2)..l).all(|m| !smooth(m)),
                "w {w}, slot {w_slot}: {l} is not the smallest"
            );
        }
    }

    #[test]
    fn one_query_against_panoramas_of_other_widths_and_wide_slots() {
        let mut rng = ChaCha8Rng::seed_from_u64(16);
        let new = smooth_image(&mut rng, 72, 30);
        let q = Query::new(new.clone());
        // 570 and 576 share an FFT length; 700 has its own; 9-column slots fit the stored
        // spectra, 36-column slots (2 slots) need a longer transform.
        for pw in [570, 576, 700] {
            let pano = smooth_image(&mut rng, pw, 30);
            let prepared = Panorama::new(pano.clone());
            for slots in [8, 2] {
                let fast = prepared.ima_query(&q, 0, slots);
                let reference = ima_reference(&new, &pano, slots, false);
                assert_same(fast, reference, &format!("{pw} columns, {slots} slots"));
            }
        }
        let lengths: Vec<(usize, usize)> = q
            .spectra
            .lock()
            .unwrap()
            .iter()
            .map(|(s, l, _)| (*s, *l))
            .collect();
        assert_eq!(lengths.len(), 4, "{lengths:?}"); // (8, 600), (2, ≥605), (8, 720), (2, ≥735)
    }

    #[test]
    fn last_frequencies_summed_alone_and_wider_slots_agree_with_the_reference() {
        let mut rng = ChaCha8Rng::seed_from_u64(23);
        // (panorama width, FFT length for 9-column slots, frequencies in its last block):
        // 1 and 2 are summed lane by lane, 5 as a padded block.
        for (pw, l, tail) in [(565, 576, 1), (442, 450, 2), (576, 600, 5)] {
            assert_eq!(fft_len(pw, 9), l);
            assert_eq!((l / 2 + 1) % BLOCK, tail);
            let pano = smooth_image(&mut rng, pw, 58);
            let prepared = Panorama::new(pano.clone());
            let mut new = cut(&pano, pw / 3, 72, 0, 58);
            add_noise(&mut rng, &mut new, 3.0);
            let q = Query::new(new.clone());
            for slots in [8, 2, 4] {
                let reference = ima_reference(&new, &pano, slots, false);
                for portable in [true, false] {
                    let t = prepared.tables(&q, 0, slots, None, portable).unwrap();
                    let fast = t.best(&t.sums(false), |_| true);
                    assert_same(fast, reference, &format!("{pw} columns, {slots} slots"));
                }
            }
            // 36-column slots (2 slots) needed a longer length, made once and kept; it also
            // serves the 18-column slots (4 slots).
            let kept: Vec<usize> = prepared
                .spectra
                .lock()
                .unwrap()
                .iter()
                .map(|sp| sp.l)
                .collect();
            assert_eq!(kept, vec![l, fft_len(pw, 36)], "{pw} columns");
        }
    }

    #[test]
    fn portable_and_vector_kernels_agree() {
        let mut rng = ChaCha8Rng::seed_from_u64(17);
        let pano = smooth_image(&mut rng, 576, 58);
        let prepared = Panorama::new(pano.clone());
        let mut new = cut(&pano, 200, 72, 0, 58);
        add_noise(&mut rng, &mut new, 3.0);
        let q = Query::new(new);
        let a = prepared.tables(&q, 0, 8, None, true).unwrap();
        let b = prepared.tables(&q, 0, 8, None, false).unwrap();
        assert_eq!(a.match_slot, b.match_slot);
        // Both sum f32 products, fused or not: they agree far inside the reference tolerance.
        for (x, y) in a.match_val.iter().zip(&b.match_val) {
            assert!((x - y).abs() < SAME_BEST_MATCH, "{x} vs {y}");
        }
    }

    #[test]
    fn a_map_in_batches_gives_each_panoramas_own_result() {
        // More panoramas than one batch, of three FFT lengths (565 and 570 share one) and two
        // heights, one narrower than a wide slot needs: each result is what that panorama
        // alone gives, to the bit, and the plain comparison is table 1's.
        let mut rng = ChaCha8Rng::seed_from_u64(23);
        let shapes = [(565, 58), (570, 58), (700, 64), (565, 64), (300, 58)];
        let imgs: Vec<Grey> = (0..2 * MAP_BATCH + 3)
            .map(|k| {
                let (w, h) = shapes[k % shapes.len()];
                smooth_image(&mut rng, w, h)
            })
            .collect();
        let panos: Vec<Panorama> = imgs.iter().cloned().map(Panorama::new).collect();
        let refs: Vec<&Panorama> = panos.iter().collect();
        let mut new = cut(&imgs[3], 100, 72, 3, 58);
        add_noise(&mut rng, &mut new, 3.0);
        for (slots, rho) in [(8, 1.1), (2, 1.2)] {
            let z = Zoomed::new(&new, rho);
            let all = ima_zoomed_all(&refs, &z, slots);
            assert_eq!(all.len(), panos.len());
            for (k, (p, got)) in panos.iter().zip(&all).enumerate() {
                assert_eq!(*got, p.ima_zoomed(&z, slots), "panorama {k}, {slots} slots");
                let row0 = (p.height() - new.h) / 2;
                let band = cut(p.image(), 0, p.width(), row0, new.h);
                let reference = ima_reference(&new, &band, slots, false);
                assert_same(
                    got.plain,
                    reference,
                    &format!("panorama {k}, {slots} slots"),
                );
            }
        }
    }

    #[test]
    fn degenerate_inputs_give_no_match() {
        let mut rng = ChaCha8Rng::seed_from_u64(15);
        let pano = smooth_image(&mut rng, 100, 10);
        let new = smooth_image(&mut rng, 4, 10);
        let prepared = Panorama::new(pano.clone());
        assert_eq!(prepared.ima(&new, 0, 0), NO_MATCH);
        assert_eq!(prepared.ima(&new, 0, 5), NO_MATCH); // W_slot = 0
        assert_eq!(ima_reference(&new, &pano, 5, false), NO_MATCH);
    }

    #[test]
    fn black_rule_places_a_partly_overlapping_image() {
        let mut rng = ChaCha8Rng::seed_from_u64(21);
        let mut pano = smooth_image(&mut rng, 288, 40);
        for r in 0..40 {
            for c in 144..288 {
                pano.px[r * 288 + c] = 0.0;
            }
        }
        let full = smooth_image(&mut rng, 288, 40);
        // Truth: the image starts at 120; its first 24 columns overlap the filled part.
        let mut truth = full.clone();
        for r in 0..40 {
            for c in 0..144 {
                truth.px[r * 288 + c] = pano.px[r * 288 + c];
            }
        }
        let mut new = cut(&truth, 120, 64, 0, 40);
        add_noise(&mut rng, &mut new, 2.0);
        let with_rule = ima_reference(&new, &pano, 8, true);
        assert_eq!(with_rule.col, 120);
        assert!(with_rule.best_match > 0.9, "match {}", with_rule.best_match);
        // Without the rule the black slots add nothing: the match is much weaker.
        let without = ima_reference(&new, &pano, 8, false);
        assert!(without.best_match < 0.6 * with_rule.best_match);
        // The fast tables with the black rule agree with the reference.
        let t = Panorama::new(pano.clone())
            .tables(&Query::new(new.clone()), 0, 8, None, false)
            .unwrap();
        let fast = t.best(&t.sums(true), |_| true);
        assert_same(fast, with_rule, "black rule");
    }

    /// Snapshots of a known panorama: 12, 72 wide, starting at 48k + jitter (±3, so the step
    /// varies by up to ±6), with noise. Returns the snapshots and the true columns.
    fn snapshots_of(rng: &mut ChaCha8Rng, pano: &Grey) -> (Vec<Grey>, Vec<usize>) {
        let mut snaps = Vec::new();
        let mut truth = Vec::new();
        for k in 0..12usize {
            let col = if k == 0 {
                0
            } else {
                (48 * k as i64 + rng.gen_range(-3..=3)) as usize
            };
            let mut s = cut(pano, col, 72, 0, pano.h);
            add_noise(rng, &mut s, 2.0);
            snaps.push(s);
            truth.push(col);
        }
        (snaps, truth)
    }

    #[test]
    fn build_panorama_recovers_snapshot_columns() {
        for seed in [31, 32] {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let pano = smooth_image(&mut rng, 576, 58);
            let (snaps, truth) = snapshots_of(&mut rng, &pano);
            let (rebuilt, cols) = build_panorama(&snaps, 576, 8).unwrap();
            assert_eq!(cols.len(), 12);
            for (k, (&c, &t)) in cols.iter().zip(&truth).enumerate() {
                assert!(
                    circular_distance(c, t, 576) <= 1,
                    "seed {seed} snapshot {k}: at {c}, truth {t}"
                );
            }
            assert_eq!((rebuilt.w, rebuilt.h), (576, 58));
            let mean_abs = rebuilt
                .px
                .iter()
                .zip(&pano.px)
                .map(|(a, b)| f64::from((a - b).abs()))
                .sum::<f64>()
                / pano.px.len() as f64;
            assert!(
                mean_abs < 2.0,
                "seed {seed}: mean |rebuilt − original| = {mean_abs}"
            );
        }
    }

    #[test]
    fn build_panorama_rejects_bad_input() {
        let mut rng = ChaCha8Rng::seed_from_u64(33);
        let pano = smooth_image(&mut rng, 576, 30);
        let (mut snaps, _) = snapshots_of(&mut rng, &pano);
        // Too few snapshots to fill the panorama.
        assert!(build_panorama(&snaps[..4], 576, 8).is_err());
        // A snapshot of another size.
        snaps[5] = cut(&pano, 240, 70, 0, 30);
        let err = build_panorama(&snaps, 576, 8).unwrap_err();
        assert!(err.contains("snapshot 5"), "{err}");
        assert!(build_panorama(&[], 576, 8).is_err());
        assert!(build_panorama(&snaps[..1], 50, 8).is_err()); // wider than the panorama
    }

    #[test]
    fn zoom_identity_and_sizes() {
        let mut rng = ChaCha8Rng::seed_from_u64(41);
        let img = smooth_image(&mut rng, 72, 58);
        let same = zoom(&img, 1.0);
        assert_eq!((same.w, same.h), (72, 58));
        for (a, b) in same.px.iter().zip(&img.px) {
            assert!((a - b).abs() < 1e-4);
        }
        let small = zoom(&img, rho_out(1.1));
        assert_eq!((small.w, small.h), (66, 53)); // round(66.0), round(53.17)
        let half = zoom(&img, 0.5);
        assert_eq!((half.w, half.h), (36, 29));
        let big = zoom(&img, 1.3);
        assert_eq!((big.w, big.h), (72, 58));
    }

    #[test]
    fn zoom_in_keeps_the_centre() {
        let mut rng = ChaCha8Rng::seed_from_u64(42);
        let img = smooth_image(&mut rng, 71, 51); // odd: the centre is a pixel
        let rho = 1.25;
        let big = zoom(&img, rho);
        let (cx, cy) = (35usize, 25usize);
        assert!((big.px[cy * 71 + cx] - img.px[cy * 71 + cx]).abs() < 1e-4);
        // 8 px right of the centre in the zoomed image is 8 / 1.25 = 6.4 px in the original.
        let expected = 0.6 * img.px[cy * 71 + cx + 6] + 0.4 * img.px[cy * 71 + cx + 7];
        assert!((big.px[cy * 71 + cx + 8] - expected).abs() < 1e-3);
        // Shrinking then enlarging a smooth image stays close in the centre.
        let back = zoom(&zoom(&img, 1.25), 0.8);
        assert_eq!((back.w, back.h), (57, 41));
    }

    #[test]
    fn ima_zoom_recovers_a_zoomed_view() {
        let mut rng = ChaCha8Rng::seed_from_u64(43);
        let pano = smooth_image(&mut rng, 576, 58);
        let prepared = Panorama::new(pano.clone());
        let col = 300;
        let plain_view = cut(&pano, col, 72, 0, 58);
        let r = prepared.ima_zoom(&plain_view, 8, 1.2);
        assert_eq!((r.zoom, r.col), (Zoom::None, col));
        assert!(r.best_match > 0.99);
        // A view magnified by 1 / rho_out(1.2): zooming it out by rho_out undoes that.
        let rho_in = 1.2;
        let magnified = zoom(&plain_view, 1.0 / rho_out(rho_in));
        let r = prepared.ima_zoom(&magnified, 8, rho_in);
        assert_eq!(r.zoom, Zoom::Out);
        assert!(circular_distance(r.col, col, 576) <= 1, "col {}", r.col);
        assert!(r.best_match > prepared.ima(&magnified, 0, 8).best_match);
        // No zoom requested: the plain comparison only.
        let r0 = prepared.ima_zoom(&magnified, 8, 1.0);
        assert_eq!(r0.zoom, Zoom::None);
    }

    #[test]
    fn ima_zoom_recovers_a_shrunk_view() {
        // A view from farther away: a wider crop of the world shrunk to the image size,
        // i.e. the panorama's content appears smaller by rho_in; zooming in by rho_in undoes it.
        let mut rng = ChaCha8Rng::seed_from_u64(44);
        let world = smooth_image(&mut rng, 576, 70);
        let pano = cut(&world, 0, 576, 7, 56);
        let prepared = Panorama::new(pano);
        let (col, rho_in) = (200, 1.25);
        let wide = cut(&world, col - 9, 90, 0, 70); // 90 × 70 = 1.25 × (72 × 56), same centre
        let shrunk = zoom(&wide, 1.0 / rho_in);
        assert_eq!((shrunk.w, shrunk.h), (72, 56));
        let r = prepared.ima_zoom(&shrunk, 8, rho_in);
        assert_eq!(r.zoom, Zoom::In);
        assert!(circular_distance(r.col, col, 576) <= 1, "col {}", r.col);
        assert!(r.best_match > prepared.ima(&shrunk, 0, 8).best_match);
    }

    #[test]
    fn equations() {
        assert!((rho_out(1.1) - 1.1 / 1.2).abs() < 1e-12);
        assert!((virtual_shift_m(1.2, 4.0) - 0.6667).abs() < 1e-4);
        assert_eq!(compass_rad(0, 576), 0.0);
        assert!((compass_rad(144, 576) - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        assert!((compass_rad(576 + 288, 576) - std::f64::consts::PI).abs() < 1e-12);
        assert_eq!(compass_rad(3, 0), 0.0);
    }
}
