//! A wall map and a 2-D ray caster. Frames: everything here is in `map`.

use fieldcal_ingest::trial::Environment;
use nalgebra::{Point2, Vector2};

/// Where a ray hits a wall.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hit {
    pub range_m: f64,
    pub wall: usize,
    /// Angle between the ray and the wall normal, in [0, pi/2].
    pub incidence_rad: f64,
}

/// A hit of [`World::cast_dir_cos_with_derivatives`]: range, |cos| of the incidence and
/// their derivatives by the ray's heading (radians, counter-clockwise) and origin (map).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RayHit {
    pub range_m: f64,
    pub cos_incidence: f64,
    pub d_range_d_heading: f64,
    pub d_range_d_origin: Vector2<f64>,
    pub d_cos_d_heading: f64,
}

/// Wall segments, each stored as (a, b - a, unit normal).
#[derive(Debug, Clone)]
pub struct World {
    walls: Vec<(Point2<f64>, Vector2<f64>, Vector2<f64>)>,
}

impl World {
    pub fn new(env: &Environment) -> Self {
        let walls = env
            .walls
            .iter()
            .map(|w| {
                let a = Point2::new(w.a[0], w.a[1]);
                let d = Point2::new(w.b[0], w.b[1]) - a;
                let n = Vector2::new(-d.y, d.x).normalize();
                (a, d, n)
            })
            .collect();
        World { walls }
    }

    /// Nearest wall hit by the ray from `origin_in_map` along `heading_rad`, if any.
    pub fn cast(&self, origin_in_map: Point2<f64>, heading_rad: f64) -> Option<Hit> {
        self.nearest(origin_in_map, heading_rad)
            .map(|(range_m, wall, cos_incidence)| Hit {
                range_m,
                wall,
                incidence_rad: cos_incidence.acos(),
            })
    }

    /// [`Self::cast`] along a unit direction, giving the range and the cosine of the
    /// incidence (no trigonometry: the laser model rotates precomputed beam directions and
    /// needs only the cosine).
    pub fn cast_dir_cos(
        &self,
        origin_in_map: Point2<f64>,
        dir_in_map: Vector2<f64>,
    ) -> Option<(f64, f64)> {
        self.nearest_along(origin_in_map, dir_in_map)
            .map(|(range_m, _, cos_incidence)| (range_m, cos_incidence))
    }

    /// [`Self::cast_dir_cos`] with the hit's derivatives by the ray's heading and origin
    /// (the same wall held: exact except where a small turn or shift would move the hit off
    /// the wall's end or behind another wall).
    pub fn cast_dir_cos_with_derivatives(
        &self,
        origin_in_map: Point2<f64>,
        dir_in_map: Vector2<f64>,
    ) -> Option<RayHit> {
        let (range_m, wall, cos_incidence) = self.nearest_along(origin_in_map, dir_in_map)?;
        Some(self.hit_with_derivatives(range_m, wall, cos_incidence, dir_in_map))
    }

    /// The [`RayHit`] of a ray along `dir_in_map` that hits `wall` at `range_m`.
    fn hit_with_derivatives(
        &self,
        range_m: f64,
        wall: usize,
        cos_incidence: f64,
        dir_in_map: Vector2<f64>,
    ) -> RayHit {
        let (_, d, n) = &self.walls[wall];
        // range = ((a − o) × d) / (dir × d); turning dir by dφ changes dir × d by −dir·d dφ.
        let denom = dir_in_map.x * d.y - dir_in_map.y * d.x;
        let along_normal = dir_in_map.dot(n);
        let dir_turned = Vector2::new(-dir_in_map.y, dir_in_map.x);
        RayHit {
            range_m,
            cos_incidence,
            d_range_d_heading: range_m * dir_in_map.dot(d) / denom,
            d_range_d_origin: Vector2::new(-d.y / denom, d.x / denom),
            d_cos_d_heading: along_normal.signum() * dir_turned.dot(n),
        }
    }

    /// [`Self::cast_dir_cos_with_derivatives`] of up to [`RAYS`] rays at once, bit for bit
    /// the same hits: ray `i` starts at (`ox[i]`, `oy[i]`) along the unit (`ux[i]`, `uy[i]`),
    /// and its hit goes to `out[i]`. Every wall is tested against all rays in one branch-free
    /// loop, which the compiler vectorizes (AVX2 where the CPU has it), where the ray-by-ray
    /// cast takes a hard-to-predict branch per wall.
    pub fn cast_rays_with_derivatives(
        &self,
        ox: &[f64],
        oy: &[f64],
        ux: &[f64],
        uy: &[f64],
        out: &mut [Option<RayHit>],
    ) {
        let n = out.len();
        assert!(n <= RAYS && ox.len() == n && oy.len() == n && ux.len() == n && uy.len() == n);
        // Lanes past `n` stay zero: a ray of no direction hits nothing.
        let mut rays = Rays::default();
        rays.ox[..n].copy_from_slice(ox);
        rays.oy[..n].copy_from_slice(oy);
        rays.ux[..n].copy_from_slice(ux);
        rays.uy[..n].copy_from_slice(uy);
        let mut t = [f64::INFINITY; RAYS];
        let mut wall = [0u64; RAYS];
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2 (checked just above).
            unsafe { nearest_of_rays_avx2(&self.walls, &rays, &mut t, &mut wall) };
        } else {
            nearest_of_rays(&self.walls, &rays, &mut t, &mut wall);
        }
        #[cfg(not(target_arch = "x86_64"))]
        nearest_of_rays(&self.walls, &rays, &mut t, &mut wall);
        for i in 0..n {
            out[i] = t[i].is_finite().then(|| {
                let dir = Vector2::new(ux[i], uy[i]);
                let n = &self.walls[wall[i] as usize].2;
                self.hit_with_derivatives(
                    t[i],
                    wall[i] as usize,
                    dir.dot(n).abs().clamp(0.0, 1.0),
                    dir,
                )
            });
        }
    }

    /// (range, wall index, |cos| of the incidence in [0, 1]) of the nearest hit.
    fn nearest(&self, origin_in_map: Point2<f64>, heading_rad: f64) -> Option<(f64, usize, f64)> {
        self.nearest_along(
            origin_in_map,
            Vector2::new(heading_rad.cos(), heading_rad.sin()),
        )
    }

    fn nearest_along(
        &self,
        origin_in_map: Point2<f64>,
        dir: Vector2<f64>,
    ) -> Option<(f64, usize, f64)> {
        let mut best: Option<(f64, usize)> = None;
        for (i, (a, d, _)) in self.walls.iter().enumerate() {
            // Solve origin + t * dir = a + u * d.
            let denom = dir.x * d.y - dir.y * d.x;
            if denom.abs() < 1e-12 {
                continue;
            }
            let ao = a - origin_in_map;
            let t_num = ao.x * d.y - ao.y * d.x;
            // Walls behind the ray (t ≤ 0, the signs differ) need no division.
            if t_num == 0.0 || (t_num > 0.0) != (denom > 0.0) {
                continue;
            }
            let t = t_num / denom;
            if t <= 1e-9 || best.is_some_and(|b| t >= b.0) {
                continue;
            }
            let u = (ao.x * dir.y - ao.y * dir.x) / denom;
            if (0.0..=1.0).contains(&u) {
                best = Some((t, i));
            }
        }
        best.map(|(t, i)| (t, i, dir.dot(&self.walls[i].2).abs().clamp(0.0, 1.0)))
    }
}

/// Rays per call of [`World::cast_rays_with_derivatives`].
pub const RAYS: usize = 64;

/// [`RAYS`] rays by coordinate: origins (`ox`, `oy`) and unit directions (`ux`, `uy`).
struct Rays {
    ox: [f64; RAYS],
    oy: [f64; RAYS],
    ux: [f64; RAYS],
    uy: [f64; RAYS],
}

impl Default for Rays {
    fn default() -> Self {
        let zero = [0.0; RAYS];
        Rays {
            ox: zero,
            oy: zero,
            ux: zero,
            uy: zero,
        }
    }
}

type Wall = (Point2<f64>, Vector2<f64>, Vector2<f64>);

/// The nearest wall of every ray: distance `t` (∞: none) and index `wall`. The same tests
/// and arithmetic as [`World::nearest_along`], each wall against all rays without a branch;
/// a strictly nearer hit replaces the one kept, so ties go to the first wall as there.
#[inline(always)]
fn nearest_of_rays(walls: &[Wall], r: &Rays, t: &mut [f64; RAYS], wall: &mut [u64; RAYS]) {
    for (w, (a, d, _)) in walls.iter().enumerate() {
        for i in 0..RAYS {
            let denom = r.ux[i] * d.y - r.uy[i] * d.x;
            let (aox, aoy) = (a.x - r.ox[i], a.y - r.oy[i]);
            let t_num = aox * d.y - aoy * d.x;
            let tw = t_num / denom;
            let u = (aox * r.uy[i] - aoy * r.ux[i]) / denom;
            let hit = (denom.abs() >= 1e-12)
                & (t_num != 0.0)
                & ((t_num > 0.0) == (denom > 0.0))
                & (tw > 1e-9)
                & (tw < t[i])
                & (0.0..=1.0).contains(&u);
            t[i] = if hit { tw } else { t[i] };
            wall[i] = if hit { w as u64 } else { wall[i] };
        }
    }
}

/// [`nearest_of_rays`] compiled for AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn nearest_of_rays_avx2(walls: &[Wall], r: &Rays, t: &mut [f64; RAYS], wall: &mut [u64; RAYS]) {
    nearest_of_rays(walls, r, t, wall);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn box_centre_sees_walls_at_half_edge_and_diagonals_at_sqrt2() {
        let w = World::new(&Environment::square_box(1.8));
        let c = Point2::new(0.9, 0.9);
        for (heading, wall) in [
            (0.0, 1),
            (std::f64::consts::FRAC_PI_2, 2),
            (std::f64::consts::PI, 3),
            (-std::f64::consts::FRAC_PI_2, 0),
        ] {
            let h = w.cast(c, heading).unwrap();
            assert!(
                (h.range_m - 0.9).abs() < 1e-12 && h.wall == wall && h.incidence_rad.abs() < 1e-9,
                "{heading}: {h:?}"
            );
        }
        let h = w.cast(c, std::f64::consts::FRAC_PI_4 * 0.999).unwrap();
        assert!(
            (h.range_m - 0.9 * 2f64.sqrt()).abs() < 1e-2
                && (h.incidence_rad - std::f64::consts::FRAC_PI_4).abs() < 1e-2
        );
        assert!(w.cast(Point2::new(5.0, 5.0), 0.0).is_none());
    }

    /// Rays cast together equal rays cast one at a time, bit for bit, in worlds with walls
    /// reversed, a wall that rays meet from both sides, open sides where rays miss, rays
    /// along walls and rays through corners (ties between two walls).
    #[test]
    fn rays_cast_together_equal_rays_cast_one_at_a_time() {
        use fieldcal_ingest::trial::Wall;
        use rand::{Rng, SeedableRng};
        let boxed = Environment::square_box(2.0);
        let mut reversed = boxed.clone();
        for w in &mut reversed.walls {
            std::mem::swap(&mut w.a, &mut w.b);
        }
        let mut divided = boxed.clone();
        divided.walls.push(Wall {
            id: "middle".into(),
            a: [0.4, 1.0],
            b: [1.6, 1.0],
        });
        let mut open = boxed.clone();
        open.walls.truncate(2);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let (mut hits, mut misses) = (0, 0);
        for env in [boxed, reversed, divided, open] {
            let world = World::new(&env);
            for round in 0..40 {
                let n = rng.gen_range(1..=RAYS);
                let mut rays: Vec<(Point2<f64>, Vector2<f64>)> = (0..n)
                    .map(|_| {
                        let o = Point2::new(rng.gen_range(-0.5..2.5), rng.gen_range(-0.5..2.5));
                        let phi: f64 = rng.gen_range(-3.2..3.2);
                        (o, Vector2::new(phi.cos(), phi.sin()))
                    })
                    .collect();
                if round % 4 == 0 {
                    // Along a wall, and from the centre through a corner.
                    rays[0] = (Point2::new(0.5, 0.0), Vector2::new(1.0, 0.0));
                    let s = std::f64::consts::FRAC_1_SQRT_2;
                    rays[n - 1] = (Point2::new(1.0, 1.0), Vector2::new(s, s));
                }
                let col = |f: fn(&(Point2<f64>, Vector2<f64>)) -> f64| -> Vec<f64> {
                    rays.iter().map(f).collect()
                };
                let (ox, oy) = (col(|r| r.0.x), col(|r| r.0.y));
                let (ux, uy) = (col(|r| r.1.x), col(|r| r.1.y));
                let mut together = vec![None; n];
                world.cast_rays_with_derivatives(&ox, &oy, &ux, &uy, &mut together);
                let mut lanes = Rays::default();
                lanes.ox[..n].copy_from_slice(&ox);
                lanes.oy[..n].copy_from_slice(&oy);
                lanes.ux[..n].copy_from_slice(&ux);
                lanes.uy[..n].copy_from_slice(&uy);
                let (mut t, mut wall) = ([f64::INFINITY; RAYS], [0u64; RAYS]);
                nearest_of_rays(&world.walls, &lanes, &mut t, &mut wall);
                assert!(
                    t[n..].iter().all(|t| t.is_infinite()),
                    "a lane of no ray hit"
                );
                for (i, &(o, u)) in rays.iter().enumerate() {
                    let alone = world.cast_dir_cos_with_derivatives(o, u);
                    assert_eq!(together[i], alone, "ray {i} from {o:?} along {u:?}");
                    let scalar = world.nearest_along(o, u);
                    let portable = t[i].is_finite().then_some((t[i], wall[i] as usize));
                    assert_eq!(
                        portable,
                        scalar.map(|(t, w, _)| (t, w)),
                        "portable, ray {i}"
                    );
                    if alone.is_some() {
                        hits += 1;
                    } else {
                        misses += 1;
                    }
                }
            }
        }
        assert!(hits > 1000 && misses > 50, "{hits} hits, {misses} misses");
    }

    /// The closed-form derivatives against central differences of the cast itself, at
    /// random origins and headings inside a rotated box: as built (walls counter-clockwise),
    /// with every wall reversed (the normals and the denominators change sign), and with a
    /// free-standing wall across the middle that rays hit from either side.
    #[test]
    fn ray_derivatives_match_central_differences() {
        use fieldcal_ingest::trial::Wall;
        use rand::{Rng, SeedableRng};
        let turn = 0.3f64;
        let rotate = |p: [f64; 2]| {
            [
                p[0] * turn.cos() - p[1] * turn.sin(),
                p[0] * turn.sin() + p[1] * turn.cos(),
            ]
        };
        let mut built = Environment::square_box(2.0);
        for w in &mut built.walls {
            (w.a, w.b) = (rotate(w.a), rotate(w.b));
        }
        let mut reversed = built.clone();
        for w in &mut reversed.walls {
            std::mem::swap(&mut w.a, &mut w.b);
        }
        let mut divided = built.clone();
        divided.walls.push(Wall {
            id: "middle".into(),
            a: rotate([0.4, 1.0]),
            b: rotate([1.6, 1.0]),
        });
        let centre = Point2::from(rotate([1.0, 1.0]));
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        // Per world: whether rays met their wall along and against its normal.
        let mut sides = Vec::new();
        for env in [built, reversed, divided] {
            let world = World::new(&env);
            let (mut checked, mut signs) = (0, [false; 2]);
            while checked < 200 {
                let o = centre + Vector2::new(rng.gen_range(-0.6..0.6), rng.gen_range(-0.6..0.6));
                let phi: f64 = rng.gen_range(-3.1..3.1);
                let dir = Vector2::new(phi.cos(), phi.sin());
                let at = |o: Point2<f64>, phi: f64| {
                    world
                        .cast_dir_cos(o, Vector2::new(phi.cos(), phi.sin()))
                        .unwrap()
                };
                let Some(hit) = world.cast_dir_cos_with_derivatives(o, dir) else {
                    continue;
                };
                let h = 1e-6;
                let (up, dn) = (at(o, phi + h), at(o, phi - h));
                let (xu, xd) = (
                    at(o + Vector2::new(h, 0.0), phi),
                    at(o - Vector2::new(h, 0.0), phi),
                );
                let (yu, yd) = (
                    at(o + Vector2::new(0.0, h), phi),
                    at(o - Vector2::new(0.0, h), phi),
                );
                let fd = [
                    (up.0 - dn.0) / (2.0 * h),
                    (xu.0 - xd.0) / (2.0 * h),
                    (yu.0 - yd.0) / (2.0 * h),
                    (up.1 - dn.1) / (2.0 * h),
                ];
                // A wall's end within the step: the hit changes wall, no derivative there.
                if fd.iter().any(|v| v.abs() > 1e3) {
                    continue;
                }
                let closed = [
                    hit.d_range_d_heading,
                    hit.d_range_d_origin.x,
                    hit.d_range_d_origin.y,
                    hit.d_cos_d_heading,
                ];
                for (c, f) in closed.iter().zip(&fd) {
                    assert!(
                        (c - f).abs() < 1e-5 * (1.0 + f.abs()),
                        "{o} {phi}: {closed:?} vs {fd:?}"
                    );
                }
                // Which side of its wall the ray came from.
                let (range, wall, _) = world.nearest_along(o, dir).unwrap();
                signs[usize::from(dir.dot(&world.walls[wall].2) > 0.0)] = true;
                assert_eq!(range, hit.range_m);
                checked += 1;
            }
            sides.push(signs);
        }
        assert_eq!(
            sides,
            [[true, false], [false, true], [true, true]],
            "inside the box rays meet the walls against their normals, reversed along them, \
             and the middle wall from both sides"
        );
    }
}
