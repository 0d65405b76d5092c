//! Sub-pixel outline points of a colour blob, in pure Rust on the decoded RGB rows: along the
//! outward normal of each contour pixel, the point where a colour score that is linear in RGB
//! crosses halfway between its value just inside and just outside. Anti-aliasing and blur mix
//! colours linearly, so the half level is where the outline covers half a pixel.

/// Which colour a blob is (the score is R − B for orange, B − R for blue).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Colour {
    Orange,
    Blue,
}

impl Colour {
    pub fn name(self) -> &'static str {
        match self {
            Colour::Orange => "orange",
            Colour::Blue => "blue",
        }
    }
}

/// Packed RGB rows. Invariant: `rgb.len() == width * height * 3`.
pub struct RgbView<'a> {
    pub rgb: &'a [u8],
    pub width: usize,
    pub height: usize,
}

impl RgbView<'_> {
    fn score(&self, c: Colour, x: usize, y: usize) -> f64 {
        let i = (y * self.width + x) * 3;
        let (r, b) = (self.rgb[i] as f64, self.rgb[i + 2] as f64);
        match c {
            Colour::Orange => r - b,
            Colour::Blue => b - r,
        }
    }

    /// Bilinear score at a sub-pixel position (pixel centres at integers); `None` outside.
    fn sample(&self, c: Colour, x: f64, y: f64) -> Option<f64> {
        if x < 0.0 || y < 0.0 || x > (self.width - 1) as f64 || y > (self.height - 1) as f64 {
            return None;
        }
        let (x0, y0) = (x.floor() as usize, y.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(self.width - 1), (y0 + 1).min(self.height - 1));
        let (fx, fy) = (x - x0 as f64, y - y0 as f64);
        let a = self.score(c, x0, y0) * (1.0 - fx) + self.score(c, x1, y0) * fx;
        let b = self.score(c, x0, y1) * (1.0 - fx) + self.score(c, x1, y1) * fx;
        Some(a * (1.0 - fy) + b * fy)
    }
}

/// Refine contour pixels to sub-pixel outline points (pixel coordinates of the recorded,
/// distorted image). Points whose profile has no clear step are dropped.
pub fn refine(view: &RgbView<'_>, colour: Colour, contour_px: &[[i32; 2]]) -> Vec<[f64; 2]> {
    if contour_px.len() < 5 {
        return Vec::new();
    }
    let n = contour_px.len() as f64;
    let (cx, cy) = contour_px.iter().fold((0.0, 0.0), |(a, b), p| {
        (a + p[0] as f64 / n, b + p[1] as f64 / n)
    });
    // Profile samples along the normal, t in [−3, 2.5] px (t = 0 at the contour pixel).
    const T0: f64 = -3.0;
    const STEP: f64 = 0.25;
    const N: usize = 23;
    let mut out = Vec::with_capacity(contour_px.len());
    let mut prof = [0.0f64; N];
    'points: for p in contour_px {
        let (px, py) = (p[0] as f64, p[1] as f64);
        let (dx, dy) = (px - cx, py - cy);
        let len = dx.hypot(dy);
        if len < 1.0 {
            continue;
        }
        let (nx, ny) = (dx / len, dy / len);
        for (i, v) in prof.iter_mut().enumerate() {
            let t = T0 + STEP * i as f64;
            match view.sample(colour, px + nx * t, py + ny * t) {
                Some(s) => *v = s,
                None => continue 'points,
            }
        }
        // The sphere side as a line through t ∈ [−3, −1.5] (its shading darkens towards the
        // limb: the step at the edge is the line's value there, not a mean inside), the
        // background as the mean over t ∈ [1.75, 2.5].
        let (mut st, mut sv, mut stt, mut stv) = (0.0, 0.0, 0.0, 0.0);
        for (i, v) in prof.iter().enumerate().take(7) {
            let t = T0 + STEP * i as f64;
            st += t;
            sv += v;
            stt += t * t;
            stv += t * v;
        }
        let slope = (7.0 * stv - st * sv) / (7.0 * stt - st * st);
        let icpt = (sv - slope * st) / 7.0;
        let outer = prof[19..].iter().sum::<f64>() / 4.0;
        let level = |t: f64| (icpt + slope * t + outer) / 2.0;
        let mut found = None;
        for i in 6..19 {
            let (t1, t2) = (T0 + STEP * i as f64, T0 + STEP * (i + 1) as f64);
            let (d1, d2) = (prof[i] - level(t1), prof[i + 1] - level(t2));
            if d1 >= 0.0 && d2 < 0.0 {
                found = Some(t1 + STEP * d1 / (d1 - d2));
                break;
            }
        }
        let Some(t) = found else { continue };
        if icpt + slope * t - outer < 20.0 {
            continue; // no clear step between sphere and background
        }
        out.push([px + nx * t, py + ny * t]);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_half_covered_edge_is_found_at_its_sub_pixel_position() {
        // A disc of radius 15.3 px centred at (40.4, 30.7), coverage-weighted (16×16 samples).
        let (w, h) = (80usize, 60usize);
        let (cx, cy, r) = (40.4, 30.7, 15.3);
        let mut rgb = vec![0u8; w * h * 3];
        let mut contour = Vec::new();
        for y in 0..h {
            for x in 0..w {
                let mut cov = 0.0;
                for sy in 0..16 {
                    for sx in 0..16 {
                        let (u, v) = (
                            x as f64 - 0.5 + (sx as f64 + 0.5) / 16.0,
                            y as f64 - 0.5 + (sy as f64 + 0.5) / 16.0,
                        );
                        if (u - cx).hypot(v - cy) < r {
                            cov += 1.0 / 256.0;
                        }
                    }
                }
                let mix = |a: f64, b: f64| (a * cov + b * (1.0 - cov)).round() as u8;
                let i = (y * w + x) * 3;
                rgb[i] = mix(250.0, 200.0);
                rgb[i + 1] = mix(110.0, 200.0);
                rgb[i + 2] = mix(10.0, 195.0);
                let d = (x as f64 - cx).hypot(y as f64 - cy);
                if d < r && d > r - 1.0 {
                    contour.push([x as i32, y as i32]);
                }
            }
        }
        let view = RgbView {
            rgb: &rgb,
            width: w,
            height: h,
        };
        let pts = refine(&view, Colour::Orange, &contour);
        assert!(pts.len() > contour.len() * 9 / 10);
        let worst = pts
            .iter()
            .map(|p| ((p[0] - cx).hypot(p[1] - cy) - r).abs())
            .fold(0.0, f64::max);
        assert!(worst < 0.15, "worst radial error {worst} px");
        assert!(refine(&view, Colour::Blue, &contour).is_empty());
    }
}
