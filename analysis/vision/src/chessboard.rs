//! Chessboard corners and planar/general PnP at the OpenCV edge.
//!
//! [`find_chessboards`] finds several boards of the same pattern in one image (the seed's
//! approach: detect one, paint it out in mid-grey, detect again) and returns their inner
//! corners in one canonical order. [`solve_pnp`], [`solve_ippe`] and [`project`] wrap
//! calib3d's pose solvers and projection for plain arrays. Pixel coordinates are those of the
//! image as given (pixel centres at integer coordinates, OpenCV's convention); a camera
//! matrix is row-major `[fx, 0, cx, 0, fy, cy, 0, 0, 1]`, distortion is plumb_bob
//! `[k1, k2, p1, p2, k3]`; a pose maps object points into the camera frame as
//! `x_cam = R(rvec)·X + tvec` (Rodrigues vector, OpenCV's convention).

use opencv::core::{
    self, Mat, Point, Point2d, Point2f, Point3d, Scalar, Size, TermCriteria, Vec3d, Vector,
};
use opencv::prelude::*;
use opencv::{calib3d, imgproc};

use crate::{Frame, Result, VisionError};

/// How one board is searched for.
#[derive(Debug, Clone, Copy)]
struct Strategy {
    /// `findChessboardCornersSB` flags of the search over the whole (painted-out) image.
    search_flags: i32,
    /// How many coarser levels of an image pyramid (each half the size of the one below, of
    /// 2×2 pixel means) are searched first, coarsest first; a finer level only once the
    /// coarser finds nothing, the full-size image last. The corners are refined at full size
    /// wherever they are found.
    coarse_levels: usize,
    /// `findChessboardCornersSB` flags of the searches of the coarser levels.
    coarse_flags: i32,
    /// Try the classic `findChessboardCorners` (with `cornerSubPix`) when SB finds nothing at
    /// full size.
    classic_fallback: bool,
}

/// The chosen strategy, from a comparison measured while writing this module (11 synthetic
/// 1024×768 two-board scenes: plain, dim, low-contrast, small, far, tiny, steep, blurred,
/// unevenly lit, JPEG; a blank and a cluttered image; one thread, two boards asked for).
///
/// Search. SB (NORMALIZE_IMAGE) over the whole image costs ~80 ms per board; over the
/// half-size copy ~20 ms, and there it finds every board of the scenes — squares down to
/// 10–12 px at full size, where the full-size search finds them down to 6 px (hence that
/// search, the former one, once the half-size one finds nothing). A quarter-size level would
/// halve the time for large boards (~8 ms per search), but it sees squares only from
/// 20–24 px: on boards of 16–32 px squares (the far starts) its searches that fail cost
/// 60–75 ms, and the far scenes took 60–108 ms instead of 40. EXHAUSTIVE changed no result
/// and costs mostly on searches that find nothing in clutter (half size: 130 against 50 ms),
/// so only the full-size search, the last resort, uses it.
///
/// Refinement at full size, worst corner error over the scenes (plain 40 px boards):
/// - SB with ACCURACY on a crop of each board: 0.35 px (0.030), 30–60 ms per board — more
///   than the search; it is worst on small squares under a strong perspective and on JPEG.
/// - `cornerSubPix`: 0.20 px (0.084), under 1 ms per board.
/// - `cornerSubPix` then the point-symmetry fit ([`refine_symmetric`]): 0.08 px (0.014),
///   1–3 ms per board.
///
/// A board found at half size is kept only if every corner's point-symmetry fit settles
/// within a quarter square of the search's corner (else the full-size search takes over).
const STRATEGY: Strategy = Strategy {
    search_flags: calib3d::CALIB_CB_NORMALIZE_IMAGE | calib3d::CALIB_CB_EXHAUSTIVE,
    coarse_levels: 1,
    coarse_flags: calib3d::CALIB_CB_NORMALIZE_IMAGE,
    classic_fallback: true,
};

/// Flags of the classic `findChessboardCorners` fallback (FAST_CHECK keeps an image with no
/// board cheap).
const CLASSIC_FLAGS: i32 = calib3d::CALIB_CB_ADAPTIVE_THRESH
    | calib3d::CALIB_CB_NORMALIZE_IMAGE
    | calib3d::CALIB_CB_FAST_CHECK;

/// How far (in squares) the paint-out of a found board reaches past its outer inner corners:
/// one square is the board's own edge, the rest covers part of a white margin.
const MASK_GROW_SQUARES: f64 = 1.5;

/// The grey a found board is painted out with.
const MASK_GREY: f64 = 128.0;

/// `cornerSubPix`'s search window, half-width as a fraction of a square.
const SUB_PIX_WINDOW: f64 = 0.3;

/// The point-symmetry fit's window: radius as a fraction of a square, and its bounds (px).
const SYM_WINDOW: f64 = 0.5;
const SYM_RADIUS_MIN: f64 = 2.0;
const SYM_RADIUS_MAX: f64 = 20.0;

/// Standard deviation (px) of the Gaussian blur of the image the point-symmetry fit samples
/// (it averages the noise and the pixel grid's aliasing; a point-symmetric blur keeps a
/// corner's symmetry).
const SYM_SIGMA: f64 = 1.0;

/// Reach of that blur's kernel (OpenCV's for SYM_SIGMA on float images: 9 taps).
const SYM_BLUR_REACH: f64 = 4.0;

/// Gauss–Newton iterations of the point-symmetry fit, and the step (px) that ends them.
const SYM_ITERATIONS: usize = 20;
const SYM_CONVERGED_PX: f64 = 5e-3;

/// The largest relative change of illumination over the point-symmetry window the fit allows.
const SYM_MAX_GAIN_CHANGE: f64 = 0.5;

/// Find up to `max_boards` chessboards of `cols`×`rows` inner corners.
///
/// Each board found is painted out (the quadrilateral of its outer inner corners grown by
/// 1.5 squares, filled with grey 128) before the next search, until `max_boards` are found or
/// a search finds nothing. The search is `findChessboardCornersSB` with NORMALIZE_IMAGE over a
/// half-size copy of the image (2×2 pixel means); once that finds nothing more, with
/// NORMALIZE_IMAGE | EXHAUSTIVE over the full-size image (boards with squares under ~11 px),
/// and then the classic `findChessboardCorners`. The corners found are refined at full size:
/// `cornerSubPix` (window ±0.3 square), then a fit of the centre of point symmetry of the
/// image around each corner (window radius 0.5 square, on the image blurred by σ = 1 px,
/// allowing for a linear change of illumination). A board from the half-size search whose
/// refined corners do not all settle within a quarter square of the search's is left to the
/// full-size search; there a corner that fit does not settle keeps `cornerSubPix`'s place.
///
/// Each board's corners come in a canonical order: row-major, `cols` corners per row, the
/// rows advancing along +x of the image and successive rows along +y, so the first corner is
/// the top-left one. (The order is well defined for boards turned less than 45° in the image;
/// beyond that it still is one of the four row-major labelings, chosen by the signs of the x
/// component of the rows and the y component of the columns.) Boards are sorted by the mean x
/// of their corners, leftmost first.
///
/// A pattern with fewer than 3 inner corners on a side is [`VisionError::Points`]; one too
/// large for the image (squares under 2 px) finds nothing.
pub fn find_chessboards(
    frame: &Frame,
    cols: i32,
    rows: i32,
    max_boards: usize,
) -> Result<Vec<Vec<[f64; 2]>>> {
    find_chessboards_with(frame, cols, rows, max_boards, &STRATEGY)
}

/// The images and buffers of one [`find_chessboards`] call, allocated once.
#[derive(Default)]
struct Scratch {
    /// The grayscale image, found boards painted out.
    gray: Mat,
    /// The coarser levels of its pyramid (`coarse[k]` of `2^(k+1)` times fewer pixels on a
    /// side, [`half_size`]), found boards painted out.
    coarse: Vec<Mat>,
    /// The corners OpenCV reads and writes.
    corners: Vector<Point2f>,
    /// The point-symmetry fit's.
    sym: SymScratch,
}

/// The buffers of [`refine_symmetric`].
#[derive(Default)]
struct SymScratch {
    /// A crop of the grayscale image as floats, and blurred.
    crop: Mat,
    blurred: Mat,
    /// The offsets of the window (one of each pair ±d).
    offsets: Vec<[f64; 2]>,
}

/// [`find_chessboards`] with the strategy given.
fn find_chessboards_with(
    frame: &Frame,
    cols: i32,
    rows: i32,
    max_boards: usize,
    strategy: &Strategy,
) -> Result<Vec<Vec<[f64; 2]>>> {
    if cols < 3 || rows < 3 {
        return Err(VisionError::Points {
            reason: format!("a chessboard needs at least 3x3 inner corners, not {cols}x{rows}"),
        });
    }
    let mut boards: Vec<Vec<[f64; 2]>> = Vec::new();
    // Squares of 2 px or more along the image's longer side, or no board can be seen.
    let longest = i64::from(frame.width().max(frame.height()));
    let shortest = i64::from(frame.width().min(frame.height()));
    let (span, short_span) = (i64::from(cols.max(rows)) + 1, i64::from(cols.min(rows)) + 1);
    if max_boards == 0 || 2 * span > longest {
        return Ok(boards);
    }
    let (nc, nr) = (cols as usize, rows as usize);
    let size = Size::new(cols, rows);
    let mut s = Scratch::default();
    imgproc::cvt_color(&frame.bgr, &mut s.gray, imgproc::COLOR_BGR2GRAY, 0)?;
    // The coarser levels in which the pattern can still have squares of 2 px.
    let mut level = 0;
    while level < strategy.coarse_levels
        && (2 * span) << (level + 1) <= longest
        && (2 * short_span) << (level + 1) <= shortest
    {
        let mut next = Mat::default();
        half_size(s.coarse.last().unwrap_or(&s.gray), &mut next)?;
        s.coarse.push(next);
        level += 1;
    }
    while boards.len() < max_boards {
        let Some(board) = detect_one(&mut s, level, size, strategy)? else {
            if level > 0 {
                // Nothing more at this level: go on at the next finer one (smaller boards).
                level -= 1;
                continue;
            }
            break;
        };
        // A board found again (its paint-out failed) would repeat forever: stop.
        let (centre, square) = (centroid(&board), mean_square_px(&board, nc));
        if boards.iter().any(|b| {
            let c = centroid(b);
            (c[0] - centre[0]).hypot(c[1] - centre[1]) < square
        }) {
            break;
        }
        paint_out(&mut s.gray, &board, nc, nr)?;
        for (k, image) in s.coarse.iter_mut().enumerate().take(level) {
            let scaled: Vec<[f64; 2]> = board.iter().map(|p| to_level(*p, k + 1)).collect();
            paint_out(image, &scaled, nc, nr)?;
        }
        boards.push(board);
    }
    boards.sort_by(|a, b| mean_x(a).total_cmp(&mean_x(b)));
    Ok(boards)
}

/// `gray` (its even part: a last odd row or column is dropped) at half size, each pixel the
/// mean of 2×2; pixel (i, j) there is centred on (2i + ½, 2j + ½) of `gray`.
fn half_size(gray: &Mat, half: &mut Mat) -> Result<()> {
    let (w, h) = (gray.cols() & !1, gray.rows() & !1);
    let even = Mat::roi(gray, core::Rect::new(0, 0, w, h))?;
    imgproc::resize(
        &even,
        half,
        Size::new(w / 2, h / 2),
        0.0,
        0.0,
        imgproc::INTER_AREA,
    )?;
    Ok(())
}

/// A point of pyramid level `level` (0 the full size, [`half_size`] from one to the next) in
/// full-size pixels: pixel `i` there covers full-size pixels `2^level·i ..= 2^level·(i + 1) − 1`.
fn from_level(p: [f64; 2], level: usize) -> [f64; 2] {
    let scale = f64::from(1u32 << level);
    let shift = (scale - 1.0) / 2.0;
    [scale * p[0] + shift, scale * p[1] + shift]
}

/// A full-size point in pixels of pyramid level `level` ([`from_level`]).
fn to_level(p: [f64; 2], level: usize) -> [f64; 2] {
    let scale = f64::from(1u32 << level);
    let shift = (scale - 1.0) / 2.0;
    [(p[0] - shift) / scale, (p[1] - shift) / scale]
}

fn mean_x(board: &[[f64; 2]]) -> f64 {
    centroid(board)[0]
}

fn centroid(board: &[[f64; 2]]) -> [f64; 2] {
    let n = board.len().max(1) as f64;
    let (sx, sy) = board
        .iter()
        .fold((0.0, 0.0), |(x, y), p| (x + p[0], y + p[1]));
    [sx / n, sy / n]
}

/// The corners, if all `n` and finite, in canonical order.
fn board_of(corners: &Vector<Point2f>, cols: usize, rows: usize) -> Option<Vec<[f64; 2]>> {
    if corners.len() != cols * rows {
        return None;
    }
    let mut board: Vec<[f64; 2]> = corners
        .iter()
        .map(|p| [f64::from(p.x), f64::from(p.y)])
        .collect();
    if !board.iter().flatten().all(|v| v.is_finite()) {
        return None;
    }
    canonical_order(&mut board, cols, rows);
    Some(board)
}

/// One board (canonical order, full-size pixels), or none: searched in pyramid level `level`
/// (0 the full-size image, then with the classic fallback); refined at full size.
fn detect_one(
    s: &mut Scratch,
    level: usize,
    size: Size,
    strategy: &Strategy,
) -> Result<Option<Vec<[f64; 2]>>> {
    let (nc, nr) = (size.width as usize, size.height as usize);
    s.corners.clear();
    let (image, flags) = match level.checked_sub(1).and_then(|k| s.coarse.get(k)) {
        Some(coarse) => (coarse, strategy.coarse_flags),
        None => (&s.gray, strategy.search_flags),
    };
    if calib3d::find_chessboard_corners_sb(image, size, &mut s.corners, flags)? {
        let Some(mut board) = board_of(&s.corners, nc, nr) else {
            return Ok(None);
        };
        board.iter_mut().for_each(|p| *p = from_level(*p, level));
        // cornerSubPix, then the point-symmetry fit of [`refine_symmetric`].
        let coarse = board.clone();
        let mut board = sub_pix(&s.gray, board, nc, &mut s.corners)?;
        let all_fitted = refine_symmetric(&s.gray, &mut board, nc, &mut s.sym)?;
        if level > 0 && !(all_fitted && same_board(&board, &coarse, nc)) {
            // Not refined to the same board: left to the next finer level.
            return Ok(None);
        }
        return Ok(Some(board));
    }
    if level > 0 || !strategy.classic_fallback {
        return Ok(None);
    }
    let Some(mut board) = classic(&s.gray, size, &mut s.corners)? else {
        return Ok(None);
    };
    refine_symmetric(&s.gray, &mut board, nc, &mut s.sym)?;
    Ok(Some(board))
}

/// The classic `findChessboardCorners` ([`CLASSIC_FLAGS`]) refined by `cornerSubPix`.
fn classic(gray: &Mat, size: Size, corners: &mut Vector<Point2f>) -> Result<Option<Vec<[f64; 2]>>> {
    let (nc, nr) = (size.width as usize, size.height as usize);
    corners.clear();
    if !calib3d::find_chessboard_corners(gray, size, corners, CLASSIC_FLAGS)? {
        return Ok(None);
    }
    match board_of(corners, nc, nr) {
        Some(board) => sub_pix(gray, board, nc, corners).map(Some),
        None => Ok(None),
    }
}

/// Whether `refined` is the board `coarse`: every corner within a quarter square of it.
fn same_board(refined: &[[f64; 2]], coarse: &[[f64; 2]], cols: usize) -> bool {
    let tol = 0.25 * mean_square_px(coarse, cols);
    refined.len() == coarse.len()
        && refined
            .iter()
            .zip(coarse)
            .all(|(a, b)| (a[0] - b[0]).hypot(a[1] - b[1]) <= tol)
}

/// `cornerSubPix` on `board` (search window 0.3 square each side, never reaching the next
/// corner); a corner that would move out of its window keeps its place. The order is kept.
fn sub_pix(
    gray: &Mat,
    mut board: Vec<[f64; 2]>,
    cols: usize,
    corners: &mut Vector<Point2f>,
) -> Result<Vec<[f64; 2]>> {
    corners.clear();
    for p in &board {
        corners.push(Point2f::new(p[0] as f32, p[1] as f32));
    }
    let half = (mean_square_px(&board, cols) * SUB_PIX_WINDOW)
        .round()
        .clamp(2.0, 15.0) as i32;
    let criteria = TermCriteria::new(
        core::TermCriteria_Type::COUNT as i32 | core::TermCriteria_Type::EPS as i32,
        40,
        0.001,
    )?;
    imgproc::corner_sub_pix(
        gray,
        corners,
        Size::new(half, half),
        Size::new(-1, -1),
        criteria,
    )?;
    let reach = f64::from(half);
    for (b, p) in board.iter_mut().zip(corners.iter()) {
        let (x, y) = (f64::from(p.x), f64::from(p.y));
        if x.is_finite() && y.is_finite() && (x - b[0]).hypot(y - b[1]) <= reach {
            *b = [x, y];
        }
    }
    Ok(board)
}

/// Move each corner of `board` to the centre of point symmetry of the image around it.
///
/// Around an inner corner a chessboard is point-symmetric (each square maps onto the
/// opposite one, of the same colour), and stays so under any locally affine view and any
/// point-symmetric blur; a corner `c` minimises `Σ_d (I(c + d) − I(c − d))²` over the
/// offsets `d` of a disc (radius [`SYM_WINDOW`] square, in [`SYM_RADIUS_MIN`],
/// [`SYM_RADIUS_MAX`] px), allowing for a linear change of illumination across it ([`symmetry_centre`]). `I` is `gray` blurred by [`SYM_SIGMA`] and interpolated
/// bilinearly; Gauss–Newton from the corner given. A corner keeps its place if the fit is
/// singular (no corner there), leaves a quarter square from its start, has less than half
/// its window in the image, needs more than [`SYM_MAX_GAIN_CHANGE`] or does not converge.
/// Whether every corner was fitted (none on boards of squares under 4 px).
fn refine_symmetric(
    gray: &Mat,
    board: &mut [[f64; 2]],
    cols: usize,
    s: &mut SymScratch,
) -> Result<bool> {
    let square = mean_square_px(board, cols);
    if !(square.is_finite() && square >= 2.0 * SYM_RADIUS_MIN) {
        return Ok(false);
    }
    let radius = (SYM_WINDOW * square)
        .round()
        .clamp(SYM_RADIUS_MIN, SYM_RADIUS_MAX);
    let reach = 0.25 * square;
    // The crop: every sample of every corner (moved at most `reach`), its bilinear neighbour
    // and the blur kernel beyond it.
    let margin = radius + reach + 2.0 + SYM_BLUR_REACH;
    let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
    for p in board.iter() {
        x0 = x0.min(p[0]);
        y0 = y0.min(p[1]);
        x1 = x1.max(p[0]);
        y1 = y1.max(p[1]);
    }
    let x0 = (x0 - margin).floor().max(0.0) as i32;
    let y0 = (y0 - margin).floor().max(0.0) as i32;
    let x1 = ((x1 + margin).ceil().min(f64::from(gray.cols()))) as i32;
    let y1 = ((y1 + margin).ceil().min(f64::from(gray.rows()))) as i32;
    if x1 - x0 < 8 || y1 - y0 < 8 {
        return Ok(false);
    }
    let crop = Mat::roi(gray, core::Rect::new(x0, y0, x1 - x0, y1 - y0))?;
    crop.convert_to(&mut s.crop, core::CV_32F, 1.0, 0.0)?;
    imgproc::gaussian_blur(
        &s.crop,
        &mut s.blurred,
        Size::new(0, 0),
        SYM_SIGMA,
        SYM_SIGMA,
        core::BORDER_REPLICATE,
    )?;
    let image = Sampled {
        px: s.blurred.data_typed::<f32>()?,
        w: (x1 - x0) as usize,
        h: (y1 - y0) as usize,
    };
    // One offset of each pair ±d: the upper half disc and the positive x axis.
    let r = radius as i32;
    s.offsets.clear();
    for j in 0..=r {
        for i in -r..=r {
            if (j > 0 || i > 0) && i * i + j * j <= r * r {
                s.offsets.push([f64::from(i), f64::from(j)]);
            }
        }
    }
    let (ox, oy) = (f64::from(x0), f64::from(y0));
    let mut all_fitted = true;
    for p in board.iter_mut() {
        match symmetry_centre(&image, [p[0] - ox, p[1] - oy], &s.offsets, reach) {
            Some(c) => *p = [c[0] + ox, c[1] + oy],
            None => all_fitted = false,
        }
    }
    Ok(all_fitted)
}

/// A row-major float image, sampled bilinearly.
struct Sampled<'a> {
    px: &'a [f32],
    w: usize,
    h: usize,
}

impl Sampled<'_> {
    /// The value and gradient (of the bilinear interpolant) at (x, y), if inside.
    fn at(&self, x: f64, y: f64) -> Option<(f64, f64, f64)> {
        let (xf, yf) = (x.floor(), y.floor());
        if !(xf >= 0.0 && yf >= 0.0 && xf + 1.0 < self.w as f64 && yf + 1.0 < self.h as f64) {
            return None;
        }
        let (fx, fy) = (x - xf, y - yf);
        let i = yf as usize * self.w + xf as usize;
        let v00 = f64::from(self.px[i]);
        let v10 = f64::from(self.px[i + 1]);
        let v01 = f64::from(self.px[i + self.w]);
        let v11 = f64::from(self.px[i + self.w + 1]);
        let top = v00 + fx * (v10 - v00);
        let bottom = v01 + fx * (v11 - v01);
        let gx = (v10 - v00) + fy * ((v11 - v01) - (v10 - v00));
        Some((top + fy * (bottom - top), gx, bottom - top))
    }
}

/// The centre of point symmetry near `start` ([`refine_symmetric`]), or none.
///
/// The residual of an offset `d` is `I(c + d) − I(c − d) − (g·d)(I(c + d) + I(c − d))`: the
/// gain gradient `g` (fitted with `c`) takes out a linear change of illumination across the
/// window, which would otherwise pull the centre towards the darker side.
fn symmetry_centre(
    image: &Sampled,
    start: [f64; 2],
    offsets: &[[f64; 2]],
    reach: f64,
) -> Option<[f64; 2]> {
    let radius = offsets.iter().map(|d| d[0].hypot(d[1])).fold(0.0, f64::max);
    let (mut c, mut g) = (start, [0.0f64; 2]);
    for _ in 0..SYM_ITERATIONS {
        // Normal equations in (cx, cy, gx, gy).
        let (mut a, mut b) = ([[0.0f64; 4]; 4], [0.0f64; 4]);
        let mut n = 0usize;
        for d in offsets {
            let (Some((v1, gx1, gy1)), Some((v2, gx2, gy2))) = (
                image.at(c[0] + d[0], c[1] + d[1]),
                image.at(c[0] - d[0], c[1] - d[1]),
            ) else {
                continue;
            };
            let gd = g[0] * d[0] + g[1] * d[1];
            let sum = v1 + v2;
            let r = (v1 - v2) - gd * sum;
            let jac = [
                (gx1 - gx2) - gd * (gx1 + gx2),
                (gy1 - gy2) - gd * (gy1 + gy2),
                -d[0] * sum,
                -d[1] * sum,
            ];
            for (ai, ji) in a.iter_mut().zip(jac) {
                for (aij, jj) in ai.iter_mut().zip(jac) {
                    *aij += ji * jj;
                }
            }
            for (bi, ji) in b.iter_mut().zip(jac) {
                *bi -= ji * r;
            }
            n += 1;
        }
        // Half the window inside the image, and both directions of the centre constrained (a
        // corner, not an edge or a flat patch).
        let (a11, a12, a22) = (a[0][0], a[0][1], a[1][1]);
        let corner = a11 * a22 - a12 * a12 > 1e-3 * (a11 + a22).powi(2);
        if 2 * n < offsets.len() || !corner {
            return None;
        }
        let x = solve_spd4(&a, &b)?;
        let mut step = [x[0], x[1]];
        let len = step[0].hypot(step[1]);
        if len > 1.0 {
            step = [step[0] / len, step[1] / len];
        }
        c = [c[0] + step[0], c[1] + step[1]];
        g = [g[0] + x[2], g[1] + x[3]];
        // The gain changing by at most half over the window (far from the centre it takes up
        // some of the asymmetry); at convergence, by less.
        let change = g[0].hypot(g[1]) * radius;
        let clamped = change > SYM_MAX_GAIN_CHANGE;
        if clamped {
            g = g.map(|v| v * SYM_MAX_GAIN_CHANGE / change);
        }
        let within = (c[0] - start[0]).hypot(c[1] - start[1]) <= reach;
        if !within {
            return None;
        }
        if len < SYM_CONVERGED_PX {
            return (!clamped).then_some(c);
        }
    }
    None
}

/// `x` with `a·x = b` for a symmetric positive definite 4×4 `a` (Cholesky), or none.
fn solve_spd4(a: &[[f64; 4]; 4], b: &[f64; 4]) -> Option<[f64; 4]> {
    let mut l = [[0.0f64; 4]; 4];
    for i in 0..4 {
        for j in 0..=i {
            let s = a[i][j] - (0..j).map(|k| l[i][k] * l[j][k]).sum::<f64>();
            if i == j {
                if s.is_nan() || s <= 0.0 {
                    return None;
                }
                l[i][i] = s.sqrt();
            } else {
                l[i][j] = s / l[j][j];
            }
        }
    }
    let mut y = [0.0f64; 4];
    for i in 0..4 {
        y[i] = (b[i] - (0..i).map(|k| l[i][k] * y[k]).sum::<f64>()) / l[i][i];
    }
    let mut x = [0.0f64; 4];
    for i in (0..4).rev() {
        x[i] = (y[i] - (i + 1..4).map(|k| l[k][i] * x[k]).sum::<f64>()) / l[i][i];
    }
    x.iter().all(|v| v.is_finite()).then_some(x)
}

/// Mean distance between neighbours within the rows (pixels).
fn mean_square_px(board: &[[f64; 2]], cols: usize) -> f64 {
    let (mut sum, mut n) = (0.0f64, 0usize);
    for row in board.chunks(cols.max(1)) {
        for w in row.windows(2) {
            sum += (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]);
            n += 1;
        }
    }
    if n == 0 {
        0.0
    } else {
        sum / n as f64
    }
}

/// Reorder a row-major `cols`×`rows` grid in place so the rows advance along +x and the
/// columns along +y (first corner top-left). Only the four row-major labelings of the grid are
/// considered (a `cols`≠`rows` grid cannot come transposed).
fn canonical_order(c: &mut [[f64; 2]], cols: usize, rows: usize) {
    if cols == 0 || rows == 0 || c.len() != cols * rows {
        return;
    }
    let row_dx: f64 = c.chunks(cols).map(|r| r[cols - 1][0] - r[0][0]).sum();
    if row_dx < 0.0 {
        c.chunks_mut(cols).for_each(|r| r.reverse());
    }
    let last = (rows - 1) * cols;
    let col_dy: f64 = (0..cols).map(|q| c[last + q][1] - c[q][1]).sum();
    if col_dy < 0.0 {
        for r in 0..rows / 2 {
            let (top, bottom) = c.split_at_mut((rows - 1 - r) * cols);
            top[r * cols..(r + 1) * cols].swap_with_slice(&mut bottom[..cols]);
        }
    }
}

/// The four outer inner corners of a board, each extrapolated `grow` squares outward along
/// the grid (its row and column neighbours), in the order TL, TR, BR, BL of the grid.
fn outer_quad(c: &[[f64; 2]], cols: usize, rows: usize, grow: f64) -> [[f64; 2]; 4] {
    let at = |r: usize, q: usize| c[r * cols + q];
    let (lr, lq) = (rows - 1, cols - 1);
    // Each outer corner, its neighbour along the row and its neighbour along the column.
    [
        (at(0, 0), at(0, 1), at(1, 0)),
        (at(0, lq), at(0, lq - 1), at(1, lq)),
        (at(lr, lq), at(lr, lq - 1), at(lr - 1, lq)),
        (at(lr, 0), at(lr, 1), at(lr - 1, 0)),
    ]
    .map(|(p, a, b)| {
        [
            p[0] + grow * ((p[0] - a[0]) + (p[0] - b[0])),
            p[1] + grow * ((p[1] - a[1]) + (p[1] - b[1])),
        ]
    })
}

/// Fill a found board (its outer inner corners extrapolated [`MASK_GROW_SQUARES`] squares
/// outward along the grid) with grey, so the next search cannot find it again.
fn paint_out(gray: &mut Mat, c: &[[f64; 2]], cols: usize, rows: usize) -> Result<()> {
    // Clamped far outside any image: fillConvexPoly clips, but keeps i32 sane.
    let clamp = |v: f64| v.round().clamp(-1.0e6, 1.0e6) as i32;
    let quad: Vector<Point> = outer_quad(c, cols, rows, MASK_GROW_SQUARES)
        .iter()
        .map(|p| Point::new(clamp(p[0]), clamp(p[1])))
        .collect();
    let mut hull = Vector::<Point>::with_capacity(4);
    imgproc::convex_hull(&quad, &mut hull, false, true)?;
    imgproc::fill_convex_poly(gray, &hull, Scalar::all(MASK_GREY), imgproc::LINE_8, 0)?;
    Ok(())
}

/// A camera pose from PnP: the object frame in the camera frame, `x_cam = R(rvec)·X + tvec`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PnpSolution {
    /// Rodrigues rotation vector (radians).
    pub rvec: [f64; 3],
    /// Translation, in the units of the object points.
    pub tvec: [f64; 3],
    /// RMS over all points of the reprojection error (pixels, Euclidean per point).
    pub reprojection_rms_px: f64,
}

/// Pose from at least 4 object/image correspondences: EPnP, then (if `refine_lm`)
/// Levenberg–Marquardt on the reprojection error (`solvePnPRefineLM`, at most 50 iterations
/// or a relative step under 1e-12). Should LM end with a larger RMS than EPnP's (it does not
/// on sane input), the EPnP pose is kept.
///
/// Fewer than 4 points, lengths that differ, or non-finite values are
/// [`VisionError::Points`]; so is an EPnP failure (degenerate points).
pub fn solve_pnp(
    object_m: &[[f64; 3]],
    image_px: &[[f64; 2]],
    k: &[f64; 9],
    dist: &[f64; 5],
    refine_lm: bool,
) -> Result<PnpSolution> {
    check_correspondences(object_m, image_px, k, dist)?;
    let obj = object_vector(object_m);
    let img = image_vector(image_px);
    let km = Mat::new_rows_cols_with_data(3, 3, k)?;
    let dm = Mat::new_rows_cols_with_data(1, 5, dist)?;
    let mut rvec = Vec3d::default();
    let mut tvec = Vec3d::default();
    let found = calib3d::solve_pnp(
        &obj,
        &img,
        &km,
        &dm,
        &mut rvec,
        &mut tvec,
        false,
        calib3d::SOLVEPNP_EPNP,
    )?;
    if !found || !finite_pose(&rvec, &tvec) {
        return Err(VisionError::Points {
            reason: "EPnP found no pose (degenerate points?)".to_string(),
        });
    }
    let mut scratch = Vector::<Point2d>::with_capacity(object_m.len());
    let rms = reprojection_rms(&obj, image_px, &rvec, &tvec, &km, &dm, &mut scratch)?;
    let mut best = (rvec, tvec, rms);
    if refine_lm {
        let criteria = TermCriteria::new(
            core::TermCriteria_Type::COUNT as i32 | core::TermCriteria_Type::EPS as i32,
            50,
            1e-12,
        )?;
        let (mut r, mut t) = (rvec, tvec);
        calib3d::solve_pnp_refine_lm(&obj, &img, &km, &dm, &mut r, &mut t, criteria)?;
        if finite_pose(&r, &t) {
            let refined = reprojection_rms(&obj, image_px, &r, &t, &km, &dm, &mut scratch)?;
            if refined <= rms {
                best = (r, t, refined);
            }
        }
    }
    Ok(solution(&best.0, &best.1, best.2))
}

/// Both IPPE poses of ONE planar target (object points coplanar, typically z = 0 in the board
/// frame; at least 4 points), best reprojection RMS first. The ratio of the second RMS to the
/// first is the usual measure of the planar pose ambiguity.
///
/// Input errors as in [`solve_pnp`]; non-coplanar object points are OpenCV's error.
pub fn solve_ippe(
    object_m: &[[f64; 3]],
    image_px: &[[f64; 2]],
    k: &[f64; 9],
    dist: &[f64; 5],
) -> Result<Vec<PnpSolution>> {
    check_correspondences(object_m, image_px, k, dist)?;
    let obj = object_vector(object_m);
    let img = image_vector(image_px);
    let km = Mat::new_rows_cols_with_data(3, 3, k)?;
    let dm = Mat::new_rows_cols_with_data(1, 5, dist)?;
    let mut rvecs = Vector::<Vec3d>::with_capacity(2);
    let mut tvecs = Vector::<Vec3d>::with_capacity(2);
    calib3d::solve_pnp_generic(
        &obj,
        &img,
        &km,
        &dm,
        &mut rvecs,
        &mut tvecs,
        false,
        calib3d::SolvePnPMethod::SOLVEPNP_IPPE,
        &Mat::default(),
        &Mat::default(),
        &mut core::no_array(),
    )?;
    let mut scratch = Vector::<Point2d>::with_capacity(object_m.len());
    let mut out = Vec::with_capacity(rvecs.len());
    for (r, t) in rvecs.iter().zip(tvecs.iter()) {
        if !finite_pose(&r, &t) {
            continue;
        }
        let rms = reprojection_rms(&obj, image_px, &r, &t, &km, &dm, &mut scratch)?;
        out.push(solution(&r, &t, rms));
    }
    if out.is_empty() {
        return Err(VisionError::Points {
            reason: "IPPE found no pose (degenerate or non-planar points?)".to_string(),
        });
    }
    out.sort_by(|a, b| a.reprojection_rms_px.total_cmp(&b.reprojection_rms_px));
    Ok(out)
}

/// Project object points through a pose and camera (`projectPoints`). Non-finite input is
/// [`VisionError::Points`]; no points give no pixels.
pub fn project(
    object_m: &[[f64; 3]],
    rvec: &[f64; 3],
    tvec: &[f64; 3],
    k: &[f64; 9],
    dist: &[f64; 5],
) -> Result<Vec<[f64; 2]>> {
    check_camera(k, dist)?;
    if !object_m
        .iter()
        .flatten()
        .chain(rvec)
        .chain(tvec)
        .all(|v| v.is_finite())
    {
        return Err(VisionError::Points {
            reason: "object points or pose have a non-finite value".to_string(),
        });
    }
    if object_m.is_empty() {
        return Ok(Vec::new());
    }
    let obj = object_vector(object_m);
    let km = Mat::new_rows_cols_with_data(3, 3, k)?;
    let dm = Mat::new_rows_cols_with_data(1, 5, dist)?;
    let mut px = Vector::<Point2d>::with_capacity(object_m.len());
    calib3d::project_points_def(
        &obj,
        &Vec3d::from_array(*rvec),
        &Vec3d::from_array(*tvec),
        &km,
        &dm,
        &mut px,
    )?;
    Ok(px.iter().map(|p| [p.x, p.y]).collect())
}

fn check_camera(k: &[f64; 9], dist: &[f64; 5]) -> Result<()> {
    if !k.iter().chain(dist).all(|v| v.is_finite()) {
        return Err(VisionError::Points {
            reason: "camera matrix or distortion has a non-finite value".to_string(),
        });
    }
    Ok(())
}

fn check_correspondences(
    object_m: &[[f64; 3]],
    image_px: &[[f64; 2]],
    k: &[f64; 9],
    dist: &[f64; 5],
) -> Result<()> {
    check_camera(k, dist)?;
    let reason = if object_m.len() != image_px.len() {
        format!(
            "{} object points but {} image points",
            object_m.len(),
            image_px.len()
        )
    } else if object_m.len() < 4 {
        format!("PnP needs at least 4 points, got {}", object_m.len())
    } else if !object_m
        .iter()
        .flatten()
        .chain(image_px.iter().flatten())
        .all(|v| v.is_finite())
    {
        "a point has a non-finite coordinate".to_string()
    } else {
        return Ok(());
    };
    Err(VisionError::Points { reason })
}

fn object_vector(object_m: &[[f64; 3]]) -> Vector<Point3d> {
    object_m
        .iter()
        .map(|p| Point3d::new(p[0], p[1], p[2]))
        .collect()
}

fn image_vector(image_px: &[[f64; 2]]) -> Vector<Point2d> {
    image_px.iter().map(|p| Point2d::new(p[0], p[1])).collect()
}

fn finite_pose(r: &Vec3d, t: &Vec3d) -> bool {
    r.iter().chain(t.iter()).all(|v| v.is_finite())
}

fn solution(r: &Vec3d, t: &Vec3d, rms: f64) -> PnpSolution {
    PnpSolution {
        rvec: [r[0], r[1], r[2]],
        tvec: [t[0], t[1], t[2]],
        reprojection_rms_px: rms,
    }
}

/// RMS (over points) of the Euclidean reprojection error; `scratch` holds the projections.
fn reprojection_rms(
    obj: &Vector<Point3d>,
    image_px: &[[f64; 2]],
    rvec: &Vec3d,
    tvec: &Vec3d,
    km: &impl core::ToInputArray,
    dm: &impl core::ToInputArray,
    scratch: &mut Vector<Point2d>,
) -> Result<f64> {
    calib3d::project_points_def(obj, rvec, tvec, km, dm, scratch)?;
    let sum: f64 = scratch
        .iter()
        .zip(image_px)
        .map(|(p, q)| (p.x - q[0]).powi(2) + (p.y - q[1]).powi(2))
        .sum();
    Ok((sum / image_px.len().max(1) as f64).sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::encode_png_rgb;
    use std::time::Instant;

    const W: usize = 1024;
    const H: usize = 768;
    const SQUARE_PX: f64 = 40.0;

    /// 3×3 row-major matrix product.
    fn mul(a: &[f64; 9], b: &[f64; 9]) -> [f64; 9] {
        let mut m = [0.0; 9];
        for r in 0..3 {
            for c in 0..3 {
                m[r * 3 + c] = (0..3).map(|i| a[r * 3 + i] * b[i * 3 + c]).sum();
            }
        }
        m
    }

    fn inverse(m: &[f64; 9]) -> [f64; 9] {
        let [a, b, c, d, e, f, g, h, i] = *m;
        let det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g);
        let adj = [
            e * i - f * h,
            c * h - b * i,
            b * f - c * e,
            f * g - d * i,
            a * i - c * g,
            c * d - a * f,
            d * h - e * g,
            b * g - a * h,
            a * e - b * d,
        ];
        adj.map(|v| v / det)
    }

    fn apply(m: &[f64; 9], u: f64, v: f64) -> [f64; 2] {
        let w = m[6] * u + m[7] * v + m[8];
        [
            (m[0] * u + m[1] * v + m[2]) / w,
            (m[3] * u + m[4] * v + m[5]) / w,
        ]
    }

    /// Board coordinates (squares; the 8×6 squares span [0,8]×[0,6], the white margin one more
    /// square around) to pixels: squares of `square_px`, a mild perspective about the board
    /// centre, a turn by `angle` and the centre placed at `centre`.
    fn board_homography(centre: [f64; 2], angle: f64, persp: [f64; 2], square_px: f64) -> [f64; 9] {
        let q = square_px;
        let s = [q, 0.0, -4.0 * q, 0.0, q, -3.0 * q, 0.0, 0.0, 1.0];
        let p = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, persp[0], persp[1], 1.0];
        let (sn, cs) = angle.sin_cos();
        let rt = [cs, -sn, centre[0], sn, cs, centre[1], 0.0, 0.0, 1.0];
        mul(&rt, &mul(&p, &s))
    }

    /// The true inner corners (row-major, first top-left) of a board.
    fn true_corners(h: &[f64; 9]) -> Vec<[f64; 2]> {
        (1..=5)
            .flat_map(|j| (1..=7).map(move |i| (i, j)))
            .map(|(i, j)| apply(h, i as f64, j as f64))
            .collect()
    }

    /// Grey levels of a rendering: black squares, white squares and margin, background.
    #[derive(Clone, Copy)]
    struct Look {
        black: f64,
        white: f64,
        background: f64,
        /// Standard deviation of the (deterministic) per-pixel noise.
        noise_sd: f64,
    }

    const PLAIN: Look = Look {
        black: 20.0,
        white: 235.0,
        background: 128.0,
        noise_sd: 0.0,
    };

    /// The boards drawn on the background, 4×4 supersampled per pixel (pixel (x, y) covers
    /// [x−½, x+½]×[y−½, y+½]), then the noise added.
    fn render(boards: &[[f64; 9]], look: Look) -> Vec<u8> {
        let inv: Vec<[f64; 9]> = boards.iter().map(inverse).collect();
        let mut noise = gaussian(0x2545_F491_4F6C_DD1D);
        let mut rgb = vec![0u8; W * H * 3];
        for y in 0..H {
            for x in 0..W {
                let (xf, yf) = (x as f64, y as f64);
                let hit = inv.iter().find(|hi| {
                    let [u, v] = apply(hi, xf, yf);
                    (-1.2..9.2).contains(&u) && (-1.2..7.2).contains(&v)
                });
                let mut g = look.background;
                if let Some(hi) = hit {
                    let mut sum = 0.0f64;
                    for sy in 0..4 {
                        for sx in 0..4 {
                            let px = xf + (sx as f64 - 1.5) / 4.0;
                            let py = yf + (sy as f64 - 1.5) / 4.0;
                            let [u, v] = apply(hi, px, py);
                            sum += if (0.0..8.0).contains(&u) && (0.0..6.0).contains(&v) {
                                if (u.floor() + v.floor()) as i64 % 2 == 0 {
                                    look.black
                                } else {
                                    look.white
                                }
                            } else if (-1.0..9.0).contains(&u) && (-1.0..7.0).contains(&v) {
                                look.white
                            } else {
                                look.background
                            };
                        }
                    }
                    g = sum / 16.0;
                }
                if look.noise_sd > 0.0 {
                    g += look.noise_sd * noise();
                }
                let g = g.round().clamp(0.0, 255.0) as u8;
                let i = (y * W + x) * 3;
                rgb[i..i + 3].copy_from_slice(&[g, g, g]);
            }
        }
        rgb
    }

    fn frame_of(boards: &[[f64; 9]]) -> Frame {
        frame_looking(boards, PLAIN)
    }

    fn frame_looking(boards: &[[f64; 9]], look: Look) -> Frame {
        let png = encode_png_rgb(W as u32, H as u32, &render(boards, look)).unwrap();
        Frame::decode(&png, "png").unwrap()
    }

    /// Deterministic uniform draws in (0, 1) (xorshift64).
    fn uniform(seed: u64) -> impl FnMut() -> f64 {
        let mut s = seed;
        move || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            ((s >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        }
    }

    /// Deterministic standard normal draws (Box–Muller on [`uniform`]; one of each pair used).
    fn gaussian(seed: u64) -> impl FnMut() -> f64 {
        let mut u = uniform(seed);
        move || {
            let (u1, u2) = (u(), u());
            (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
        }
    }

    fn left_board() -> [f64; 9] {
        board_homography([265.0, 380.0], 0.07, [0.0004, -0.0002], SQUARE_PX)
    }

    fn right_board() -> [f64; 9] {
        board_homography([760.0, 390.0], -0.10, [-0.0003, 0.0003], SQUARE_PX)
    }

    /// The robot's far starts: two boards with 20–25 px squares under a strong perspective
    /// (the left one first).
    fn far_boards() -> [[f64; 9]; 2] {
        [
            board_homography([300.0, 430.0], 0.10, [0.0008, 0.0030], 24.0),
            board_homography([720.0, 400.0], -0.15, [-0.0010, 0.0032], 21.0),
        ]
    }

    fn max_err(found: &[[f64; 2]], truth: &[[f64; 2]]) -> f64 {
        assert_eq!(found.len(), truth.len());
        found
            .iter()
            .zip(truth)
            .map(|(a, b)| (a[0] - b[0]).hypot(a[1] - b[1]))
            .fold(0.0, f64::max)
    }

    #[test]
    fn chessboard_two_boards_are_found_in_order_and_to_a_fraction_of_a_pixel() {
        let (l, r) = (left_board(), right_board());
        let frame = frame_of(&[r, l]);
        let t0 = Instant::now();
        let boards = find_chessboards(&frame, 7, 5, 4).unwrap();
        let dt = t0.elapsed();
        println!("find_chessboards (1024x768, two boards): {dt:?}");
        assert_eq!(boards.len(), 2);
        for (found, h) in boards.iter().zip([l, r]) {
            let truth = true_corners(&h);
            // First corner top-left, rows along +x, columns along +y.
            assert!(
                (found[0][0] - truth[0][0]).abs() < 1.0,
                "{:?} vs {:?}",
                found[0],
                truth[0]
            );
            assert!(found[1][0] > found[0][0] && found[7][1] > found[0][1]);
            let e = max_err(found, &truth);
            println!("max corner error {e:.4} px");
            assert!(e < 0.15, "max corner error {e} px");
        }
        // Repeated calls (warm): the time per call.
        let n = 5;
        let t0 = Instant::now();
        for _ in 0..n {
            assert_eq!(find_chessboards(&frame, 7, 5, 4).unwrap().len(), 2);
        }
        println!("find_chessboards warm: {:?} per call", t0.elapsed() / n);
        // max_boards bounds the search.
        assert_eq!(find_chessboards(&frame, 7, 5, 1).unwrap().len(), 1);
        assert!(find_chessboards(&frame, 7, 5, 0).unwrap().is_empty());
    }

    #[test]
    fn chessboard_blank_image_has_none_and_one_board_is_one() {
        let blank = frame_of(&[]);
        assert_eq!(
            find_chessboards(&blank, 7, 5, 2).unwrap(),
            Vec::<Vec<[f64; 2]>>::new()
        );
        let r = right_board();
        let one = find_chessboards(&frame_of(&[r]), 7, 5, 2).unwrap();
        assert_eq!(one.len(), 1);
        assert!(max_err(&one[0], &true_corners(&r)) < 0.15);
        assert!(matches!(
            find_chessboards(&blank, 2, 5, 2),
            Err(VisionError::Points { .. })
        ));
        assert!(find_chessboards(&blank, 7, i32::MAX, usize::MAX)
            .unwrap()
            .is_empty());
        // Edges, corners and T-junctions everywhere, but no chessboard.
        assert!(find_chessboards(&clutter(), 7, 5, 2).unwrap().is_empty());
    }

    /// Neighbour distances (within the rows) of the true corners: shortest and longest.
    fn square_range(h: &[f64; 9]) -> (f64, f64) {
        let c = true_corners(h);
        c.chunks(7)
            .flat_map(|r| {
                r.windows(2)
                    .map(|w| (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]))
            })
            .fold((f64::MAX, 0.0), |(lo, hi), d| (lo.min(d), hi.max(d)))
    }

    #[test]
    fn chessboard_far_boards_small_squares_under_perspective_are_both_found() {
        let [l, r] = far_boards();
        for h in [l, r] {
            let mean = mean_square_px(&true_corners(&h), 7);
            let (lo, hi) = square_range(&h);
            assert!((20.0..=25.0).contains(&mean), "mean square {mean} px");
            assert!(hi / lo > 1.3, "perspective: squares of {lo}..{hi} px");
        }
        let dim = Look {
            black: 6.0,
            white: 46.0,
            background: 26.0,
            noise_sd: 1.5,
        };
        for (name, look) in [("plain", PLAIN), ("dim", dim)] {
            let frame = frame_looking(&[r, l], look);
            for max_boards in [2, 4] {
                let boards = find_chessboards(&frame, 7, 5, max_boards).unwrap();
                assert_eq!(boards.len(), 2, "{name}, max_boards {max_boards}");
                for (found, h) in boards.iter().zip([l, r]) {
                    let truth = true_corners(&h);
                    assert!((found[0][0] - truth[0][0]).abs() < 1.0);
                    assert!(found[1][0] > found[0][0] && found[7][1] > found[0][1]);
                    let e = max_err(found, &truth);
                    println!("far boards ({name}): max corner error {e:.4} px");
                    assert!(e < 0.15, "{name}: max corner error {e} px");
                }
            }
        }
    }

    /// A board too small for the coarser levels (8 px squares) is found by the full-size
    /// search, next to one the coarsest level finds.
    #[test]
    fn chessboard_small_board_is_found_at_full_size_next_to_a_large_one() {
        let tiny = board_homography([780.0, 250.0], 0.15, [0.002, -0.001], 8.0);
        let large = left_board();
        let frame = frame_of(&[tiny, large]);
        let mut s = Scratch::default();
        imgproc::cvt_color(&frame.bgr, &mut s.gray, imgproc::COLOR_BGR2GRAY, 0).unwrap();
        let mut half = Mat::default();
        half_size(&s.gray, &mut half).unwrap();
        paint_out(
            &mut half,
            &true_corners(&large)
                .iter()
                .map(|p| to_level(*p, 1))
                .collect::<Vec<_>>(),
            7,
            5,
        )
        .unwrap();
        let size = Size::new(7, 5);
        assert!(
            !calib3d::find_chessboard_corners_sb(
                &half,
                size,
                &mut s.corners,
                STRATEGY.coarse_flags
            )
            .unwrap(),
            "the half-size search does not see the small board"
        );
        let boards = find_chessboards(&frame, 7, 5, 2).unwrap();
        assert_eq!(boards.len(), 2);
        for (found, h) in boards.iter().zip([large, tiny]) {
            let e = max_err(found, &true_corners(&h));
            println!("large and small boards: max corner error {e:.4} px");
            assert!(e < 0.15, "max corner error {e} px");
        }
    }

    /// Odd image sizes (the half-size copy drops a row and a column) and a strip too thin for
    /// the half-size search.
    #[test]
    fn chessboard_odd_and_thin_images() {
        let (l, r) = (left_board(), right_board());
        let frame = frame_of(&[l, r]);
        let odd = Frame {
            bgr: Mat::roi(&frame.bgr, core::Rect::new(1, 1, 1023, 767))
                .unwrap()
                .try_clone()
                .unwrap(),
        };
        let boards = find_chessboards(&odd, 7, 5, 2).unwrap();
        assert_eq!(boards.len(), 2);
        for (found, h) in boards.iter().zip([l, r]) {
            let truth: Vec<[f64; 2]> = true_corners(&h)
                .iter()
                .map(|p| [p[0] - 1.0, p[1] - 1.0])
                .collect();
            let e = max_err(found, &truth);
            assert!(e < 0.15, "odd size: max corner error {e} px");
        }
        for (w, h) in [(1024, 1), (1024, 17), (3, 768), (16, 16)] {
            let strip = Frame {
                bgr: Mat::roi(&frame.bgr, core::Rect::new(0, 300, w, h.min(468)))
                    .unwrap()
                    .try_clone()
                    .unwrap(),
            };
            let found = find_chessboards(&strip, 7, 5, 2);
            assert!(
                matches!(&found, Ok(b) if b.is_empty()),
                "{w}x{h}: {found:?}"
            );
        }
    }

    #[test]
    fn chessboard_symmetry_fit_refines_corners_and_leaves_non_corners_alone() {
        let h = right_board();
        let truth = true_corners(&h);
        let mut u = uniform(11);
        // Up to 3 px off on each axis (the cornerSubPix corners are within 0.2 px).
        let start: Vec<[f64; 2]> = truth
            .iter()
            .map(|p| [p[0] + 6.0 * (u() - 0.5), p[1] + 6.0 * (u() - 0.5)])
            .collect();
        let mut gray = Mat::default();
        imgproc::cvt_color(&frame_of(&[h]).bgr, &mut gray, imgproc::COLOR_BGR2GRAY, 0).unwrap();
        let mut sym = SymScratch::default();
        let mut board = start.clone();
        assert!(refine_symmetric(&gray, &mut board, 7, &mut sym).unwrap());
        let e = max_err(&board, &truth);
        println!("symmetry fit from 3 px off: max corner error {e:.4} px");
        assert!(e < 0.05, "max corner error {e} px");
        // No corner (a uniform image, an edge): the corners keep their places.
        let mut blank = Mat::default();
        imgproc::cvt_color(&frame_of(&[]).bgr, &mut blank, imgproc::COLOR_BGR2GRAY, 0).unwrap();
        let mut board = start.clone();
        assert!(!refine_symmetric(&blank, &mut board, 7, &mut sym).unwrap());
        assert_eq!(board, start);
        let mut edge = blank.try_clone().unwrap();
        imgproc::rectangle(
            &mut edge,
            core::Rect::new(0, 0, 1024, 384),
            Scalar::all(20.0),
            imgproc::FILLED,
            imgproc::LINE_8,
            0,
        )
        .unwrap();
        let on_edge: Vec<[f64; 2]> = (0..35).map(|i| [200.0 + 15.0 * i as f64, 384.0]).collect();
        let mut board = on_edge.clone();
        assert!(!refine_symmetric(&edge, &mut board, 7, &mut sym).unwrap());
        assert_eq!(board, on_edge);
        // The pyramid's coordinates.
        for level in 0..4 {
            let p = [123.25, 45.5];
            let q = from_level(to_level(p, level), level);
            assert!((q[0] - p[0]).abs() < 1e-12 && (q[1] - p[1]).abs() < 1e-12);
        }
        assert_eq!(from_level([0.0, 0.0], 1), [0.5, 0.5]);
        assert_eq!(from_level([0.0, 0.0], 2), [1.5, 1.5]);
    }

    #[test]
    fn chessboard_classic_fallback_finds_a_board_to_a_fraction_of_a_pixel() {
        let r = right_board();
        let frame = frame_of(&[r]);
        let mut gray = Mat::default();
        imgproc::cvt_color(&frame.bgr, &mut gray, imgproc::COLOR_BGR2GRAY, 0).unwrap();
        let mut corners = Vector::new();
        let board = classic(&gray, Size::new(7, 5), &mut corners)
            .unwrap()
            .expect("the classic detector finds the board");
        let e = max_err(&board, &true_corners(&r));
        println!("classic + cornerSubPix: max corner error {e:.4} px");
        assert!(e < 0.15, "max corner error {e} px");
        let blank = frame_of(&[]);
        imgproc::cvt_color(&blank.bgr, &mut gray, imgproc::COLOR_BGR2GRAY, 0).unwrap();
        assert!(classic(&gray, Size::new(7, 5), &mut corners)
            .unwrap()
            .is_none());
    }

    #[test]
    fn chessboard_canonical_order_undoes_every_row_major_labeling() {
        let truth = true_corners(&left_board());
        let flip_rows = |c: &[[f64; 2]]| -> Vec<[f64; 2]> {
            c.chunks(7).flat_map(|r| r.iter().rev().copied()).collect()
        };
        let flip_cols =
            |c: &[[f64; 2]]| -> Vec<[f64; 2]> { c.chunks(7).rev().flatten().copied().collect() };
        let reversed: Vec<_> = truth.iter().rev().copied().collect();
        for mut c in [
            truth.clone(),
            flip_rows(&truth),
            flip_cols(&truth),
            reversed,
        ] {
            canonical_order(&mut c, 7, 5);
            assert_eq!(c, truth);
        }
    }

    /// Rodrigues vector to row-major rotation matrix.
    fn rodrigues(r: &[f64; 3]) -> [f64; 9] {
        let th = (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt();
        let (x, y, z) = (r[0] / th, r[1] / th, r[2] / th);
        let (s, c) = th.sin_cos();
        let v = 1.0 - c;
        [
            c + x * x * v,
            x * y * v - z * s,
            x * z * v + y * s,
            y * x * v + z * s,
            c + y * y * v,
            y * z * v - x * s,
            z * x * v - y * s,
            z * y * v + x * s,
            c + z * z * v,
        ]
    }

    const K: [f64; 9] = [1000.0, 0.0, 511.13, 0.0, 1000.0, 371.68, 0.0, 0.0, 1.0];
    const NO_DIST: [f64; 5] = [0.0; 5];

    /// A room corner: board A (7×5, 5 cm) in the object's z = 0 plane along +x, board B in the
    /// x = 0 plane along +z; 70 points. The pose puts their centroid 1 m ahead on the optical
    /// axis, looking into the corner.
    fn corner_scene() -> (Vec<[f64; 3]>, [f64; 3], [f64; 3]) {
        let mut obj = Vec::with_capacity(70);
        for j in 0..5 {
            for i in 0..7 {
                obj.push([0.05 + 0.05 * i as f64, 0.05 * j as f64, 0.0]);
            }
        }
        for j in 0..5 {
            for i in 0..7 {
                obj.push([0.0, 0.05 * j as f64, 0.05 + 0.05 * i as f64]);
            }
        }
        let rvec = [0.12, 2.30, -0.05];
        let rm = rodrigues(&rvec);
        let n = obj.len() as f64;
        let c: Vec<f64> = (0..3)
            .map(|a| obj.iter().map(|p| p[a]).sum::<f64>() / n)
            .collect();
        let rc: Vec<f64> = (0..3)
            .map(|r| (0..3).map(|a| rm[r * 3 + a] * c[a]).sum())
            .collect();
        let tvec = [-rc[0], -rc[1], 1.0 - rc[2]];
        // Every point in front of the camera.
        for p in &obj {
            let z: f64 = (0..3).map(|a| rm[6 + a] * p[a]).sum::<f64>() + tvec[2];
            assert!(z > 0.7, "point {p:?} at camera z {z}");
        }
        (obj, rvec, tvec)
    }

    fn close(a: &[f64; 3], b: &[f64; 3], tol: f64) -> bool {
        a.iter().zip(b).all(|(x, y)| (x - y).abs() < tol)
    }

    /// The pixels with deterministic Gaussian noise of standard deviation `sd` on each axis.
    fn noisy(px: &[[f64; 2]], sd: f64) -> Vec<[f64; 2]> {
        let mut n = gaussian(0x9E37_79B9_7F4A_7C15);
        px.iter()
            .map(|p| [p[0] + sd * n(), p[1] + sd * n()])
            .collect()
    }

    #[test]
    fn chessboard_pnp_recovers_a_known_pose_and_lm_improves_on_epnp() {
        let (obj, rvec, tvec) = corner_scene();
        let px = project(&obj, &rvec, &tvec, &K, &NO_DIST).unwrap();
        assert_eq!(px.len(), 70);
        assert!(px
            .iter()
            .all(|p| (0.0..1024.0).contains(&p[0]) && (0.0..768.0).contains(&p[1])));
        for lm in [false, true] {
            let s = solve_pnp(&obj, &px, &K, &NO_DIST, lm).unwrap();
            assert!(
                close(&s.rvec, &rvec, 1e-6) && close(&s.tvec, &tvec, 1e-6),
                "{s:?}"
            );
            assert!(s.reprojection_rms_px < 1e-6, "{s:?}");
        }
        // Through a distorted lens (plumb_bob order k1, k2, p1, p2, k3).
        let dist = [-0.12, 0.05, 0.001, -0.0008, 0.01];
        let px_d = project(&obj, &rvec, &tvec, &K, &dist).unwrap();
        assert!(max_err(&px_d, &px) > 1.0, "the distortion moves the pixels");
        let s = solve_pnp(&obj, &px_d, &K, &dist, true).unwrap();
        assert!(
            close(&s.rvec, &rvec, 1e-6) && close(&s.tvec, &tvec, 1e-6),
            "{s:?}"
        );
        let noisy_px = noisy(&px, 0.2);
        let epnp = solve_pnp(&obj, &noisy_px, &K, &NO_DIST, false).unwrap();
        let lm = solve_pnp(&obj, &noisy_px, &K, &NO_DIST, true).unwrap();
        println!(
            "0.2 px noise: EPnP RMS {:.5} px, LM RMS {:.5} px",
            epnp.reprojection_rms_px, lm.reprojection_rms_px
        );
        assert!(lm.reprojection_rms_px < epnp.reprojection_rms_px);
        assert!((0.1..0.4).contains(&lm.reprojection_rms_px));
        assert!(close(&lm.rvec, &rvec, 0.01) && close(&lm.tvec, &tvec, 0.01));
    }

    #[test]
    fn chessboard_ippe_gives_both_planar_poses_best_first() {
        let (obj, rvec, tvec) = corner_scene();
        let board = &obj[..35];
        let px = project(board, &rvec, &tvec, &K, &NO_DIST).unwrap();
        let sols = solve_ippe(board, &px, &K, &NO_DIST).unwrap();
        assert_eq!(sols.len(), 2);
        let best = &sols[0];
        assert!(
            close(&best.rvec, &rvec, 1e-6) && close(&best.tvec, &tvec, 1e-6),
            "{best:?}"
        );
        assert!(best.reprojection_rms_px < 1e-6);
        assert!(sols[1].reprojection_rms_px > best.reprojection_rms_px);
        // Both boards together are not planar: an error, not a panic.
        let all = project(&obj, &rvec, &tvec, &K, &NO_DIST).unwrap();
        assert!(solve_ippe(&obj, &all, &K, &NO_DIST).is_err());
        println!(
            "IPPE ambiguity ratio (noise-free): {:.3e}",
            sols[1].reprojection_rms_px / best.reprojection_rms_px.max(f64::MIN_POSITIVE)
        );
    }

    #[test]
    fn chessboard_bad_point_sets_are_errors() {
        let (obj, rvec, tvec) = corner_scene();
        let px = project(&obj, &rvec, &tvec, &K, &NO_DIST).unwrap();
        let points_err = |r: Result<PnpSolution>| matches!(r, Err(VisionError::Points { .. }));
        assert!(points_err(solve_pnp(&obj, &px[..69], &K, &NO_DIST, true)));
        assert!(points_err(solve_pnp(
            &obj[..3],
            &px[..3],
            &K,
            &NO_DIST,
            true
        )));
        assert!(points_err(solve_pnp(&[], &[], &K, &NO_DIST, false)));
        let mut bad = px.clone();
        bad[5][0] = f64::NAN;
        assert!(points_err(solve_pnp(&obj, &bad, &K, &NO_DIST, true)));
        let mut k_bad = K;
        k_bad[0] = f64::INFINITY;
        assert!(points_err(solve_pnp(&obj, &px, &k_bad, &NO_DIST, true)));
        assert!(matches!(
            solve_ippe(&obj[..3], &px[..3], &K, &NO_DIST),
            Err(VisionError::Points { .. })
        ));
        assert!(matches!(
            solve_ippe(&obj[..35], &px[..34], &K, &NO_DIST),
            Err(VisionError::Points { .. })
        ));
        assert!(matches!(
            project(&[[f64::NAN, 0.0, 1.0]], &rvec, &tvec, &K, &NO_DIST),
            Err(VisionError::Points { .. })
        ));
        assert!(project(&[], &rvec, &tvec, &K, &NO_DIST).unwrap().is_empty());
        // All points identical: an error (OpenCV's or ours), not a panic.
        let same = vec![[0.1, 0.2, 0.0]; 6];
        let same_px = vec![[500.0, 400.0]; 6];
        let _ = solve_pnp(&same, &same_px, &K, &NO_DIST, true);
        let _ = solve_ippe(&same, &same_px, &K, &NO_DIST);
    }

    /// No board: 400 random grey rectangles (edges, corners and T-junctions everywhere).
    fn clutter() -> Frame {
        let mut u = uniform(7);
        let mut rgb = vec![128u8; W * H * 3];
        for _ in 0..400 {
            let (x0, y0) = ((u() * W as f64) as usize, (u() * H as f64) as usize);
            let (w, h) = (10 + (u() * 110.0) as usize, 10 + (u() * 110.0) as usize);
            let g = (u() * 255.0) as u8;
            for y in y0..(y0 + h).min(H) {
                for x in x0..(x0 + w).min(W) {
                    let i = (y * W + x) * 3;
                    rgb[i..i + 3].copy_from_slice(&[g, g, g]);
                }
            }
        }
        let png = encode_png_rgb(W as u32, H as u32, &rgb).unwrap();
        Frame::decode(&png, "png").unwrap()
    }
}
