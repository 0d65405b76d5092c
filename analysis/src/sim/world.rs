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
}
