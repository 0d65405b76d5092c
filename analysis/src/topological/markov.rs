//! Multiple-hypothesis localization of Bellotto et al. (seed 003, section 4, table 3): the
//! virtual destination from odometry, the action model (eqs. 5–7), the sensor model (eq. 8),
//! the activity update (eqs. 9–11), the odometry reset and the visual-compass heading reset.
//! Pure: no images, no I/O.
//!
//! One step ([`Localizer::update`]) follows table 3 of the paper:
//!
//! 1. the location Q_{o*} + R(φ_{o*})·(forward, left) reached from the previous winner o*
//!    with the odometric displacement, and the node d_0 closest to it (the *virtual
//!    destination*, heading = the odometry's, MATCH = ε_M);
//! 2. the IMA destinations: the observations with MATCH > ε_M; when there are none the step
//!    returns d_0 and leaves the state untouched (no odometry reset, origins kept);
//! 3. for every destination d and origin o: Δl = |Q_d − Q_a(o)|, Δφ = wrap(φ_d − φ_a(o)),
//!    with Q_a(o) = Q_o + R(φ_o)·(forward, left) and φ_a(o) = φ_o + dyaw;
//!    P(d | o, a) = g_l(Δl)·g_φ(Δφ), Gaussians whose σ are the step's maxima of Δl and |Δφ|;
//! 4. P'(d) = Σ_o P(d | o, a)·Act(o), P''(d) = MATCH(d)·P'(d), Act(d) = P''(d) / Σ P'';
//! 5. the winner d* (highest activity, or highest MATCH without the Markov update), the
//!    odometry reset, the heading reset when MATCH(d*) > ε_φ, and O ← D.

use std::cmp::Ordering;
use std::f64::consts::{PI, TAU};

/// The floor on Δl_max (metres) in the action model: when every (d, o) pair of a step has
/// Δl = 0 (e.g. one destination exactly at Q_a) the Gaussian's σ would be 0; it is floored to
/// this instead, so g_l stays finite (and equal for all pairs, so it cancels in eq. 11).
pub const MIN_DELTA_L_MAX_M: f64 = 1e-3;

/// The floor on Δφ_max (radians) in the action model, for the same reason as
/// [`MIN_DELTA_L_MAX_M`].
pub const MIN_DELTA_PHI_MAX_RAD: f64 = 1e-3;

/// A node of the topological map (map frame, metres).
#[derive(Debug, Clone, PartialEq)]
pub struct Node {
    pub id: String,
    pub x_m: f64,
    pub y_m: f64,
}

/// The thresholds and switches of the algorithm.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Params {
    /// ε_M: IMA destinations need MATCH > epsilon_m (the virtual destination gets exactly it).
    pub epsilon_m: f64,
    /// ε_φ: the odometry heading is set to the winner's compass heading when MATCH > epsilon_phi.
    pub epsilon_phi: f64,
    /// false: "without Markov update" (table 5): the winner is the destination with the
    /// highest MATCH; activities are not used.
    pub markov: bool,
}

/// The robot's odometric motion since the last odometry reset, in the robot frame at that
/// reset (x forward, y left), plus the odometry's current absolute heading (map frame, CCW,
/// rad; set to the compass heading at the last heading reset).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Displacement {
    pub forward_m: f64,
    pub left_m: f64,
    pub dyaw_rad: f64,
    pub odometry_heading_rad: f64,
}

/// One place-recognition result: the IMA (with zoom) against node `node`'s panorama.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observation {
    pub node: usize,
    /// MATCH(d), in [0, 1].
    pub match_value: f64,
    /// The heading (map frame, CCW, rad) the visual compass gives at that node.
    pub heading_rad: f64,
}

/// One hypothesis (a destination, then an origin).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hypothesis {
    pub node: usize,
    pub heading_rad: f64,
    pub match_value: f64,
    pub activity: f64,
    /// The virtual destination (from odometry), not an IMA one.
    pub virtual_dest: bool,
}

/// What an update step decided.
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    /// The estimated node (d*, or d_0 when the IMA gave no destination).
    pub node: usize,
    /// The estimated heading (φ* or the odometry's).
    pub heading_rad: f64,
    /// MATCH(d*) (ε_M for the virtual destination; 0 when only d_0 was returned).
    pub match_value: f64,
    /// The virtual destination d_0 of this step.
    pub virtual_node: usize,
    /// The IMA gave destinations: the odometry must be reset now (displacement zero from here).
    pub reset_odometry: bool,
    /// MATCH(d*) > ε_φ: the odometry heading must be set to this (rad).
    pub heading_reset_rad: Option<f64>,
    /// The destinations after normalization, highest activity first (empty when only d_0).
    pub destinations: Vec<Hypothesis>,
}

/// The localizer's state between update steps.
#[derive(Debug, Clone)]
pub struct Localizer {
    pub nodes: Vec<Node>,
    pub params: Params,
    /// O: the origins (the previous step's destinations).
    pub origins: Vec<Hypothesis>,
    /// o*: the previous winner (index into `origins`).
    pub best: usize,
}

/// Wraps an angle (rad) into (−π, π].
pub fn wrap_angle_rad(angle_rad: f64) -> f64 {
    let r = angle_rad.rem_euclid(TAU); // [0, 2π], 2π only through rounding
    if r > PI {
        r - TAU
    } else {
        r
    }
}

/// The zero-mean Gaussian density N(0, σ²) at `value` (eq. 7's g_l and g_φ).
fn gaussian_density(value: f64, sigma: f64) -> f64 {
    (-(value * value) / (2.0 * sigma * sigma)).exp() / ((2.0 * PI).sqrt() * sigma)
}

/// The pose (x_m, y_m, heading_rad) reached from an origin after the displacement `a`:
/// Q_a = Q_o + R(φ_o)·(forward, left), φ_a = φ_o + dyaw.
fn reached_pose(node: &Node, heading_rad: f64, a: &Displacement) -> (f64, f64, f64) {
    let (sin, cos) = heading_rad.sin_cos();
    (
        node.x_m + cos * a.forward_m - sin * a.left_m,
        node.y_m + sin * a.forward_m + cos * a.left_m,
        heading_rad + a.dyaw_rad,
    )
}

/// The order of the destinations (and of the winner under the Markov update): activity
/// descending, then the IMA destination before the virtual one, then the lower node index.
/// Remaining ties (two observations of one node) keep their input order (stable sort).
fn activity_order(a: &Hypothesis, b: &Hypothesis) -> Ordering {
    b.activity
        .total_cmp(&a.activity)
        .then(a.virtual_dest.cmp(&b.virtual_dest))
        .then(a.node.cmp(&b.node))
}

impl Localizer {
    /// Start at a known node and heading (one origin, activity 1). The starting origin is an
    /// IMA-like hypothesis (`virtual_dest: false`) with MATCH 1 (the start is known).
    ///
    /// # Panics
    /// When `start_node` is not an index into `nodes` (so `nodes` must not be empty).
    pub fn new(
        nodes: Vec<Node>,
        params: Params,
        start_node: usize,
        start_heading_rad: f64,
    ) -> Self {
        assert!(
            start_node < nodes.len(),
            "Localizer::new: start node {start_node} is out of range (the map has {} nodes)",
            nodes.len()
        );
        Localizer {
            nodes,
            params,
            origins: vec![Hypothesis {
                node: start_node,
                heading_rad: start_heading_rad,
                match_value: 1.0,
                activity: 1.0,
                virtual_dest: false,
            }],
            best: 0,
        }
    }

    /// The node closest (Euclidean) to (x_m, y_m); ties go to the lower index.
    fn nearest_node(&self, x_m: f64, y_m: f64) -> usize {
        let mut best = 0;
        let mut best_d2 = f64::INFINITY;
        for (i, n) in self.nodes.iter().enumerate() {
            let d2 = (n.x_m - x_m).powi(2) + (n.y_m - y_m).powi(2);
            if d2 < best_d2 {
                best = i;
                best_d2 = d2;
            }
        }
        best
    }

    /// Table 3, one update step.
    ///
    /// - `observations` are the IMA results against the map's panoramas (any subset of the
    ///   nodes, possibly empty); those with MATCH > ε_M become destinations, observations
    ///   naming a node outside the map are ignored. Two observations of one node are two
    ///   hypotheses.
    /// - When no observation exceeds ε_M the step returns d_0 with the odometry's heading,
    ///   `match_value` 0, no odometry reset, no heading reset, no destinations, and the state
    ///   (`origins`, `best`) is left unchanged.
    /// - Otherwise the virtual destination d_0 (heading = `a.odometry_heading_rad`, MATCH =
    ///   ε_M) joins the IMA destinations as its own hypothesis (even when its node is also an
    ///   IMA destination), the activities are updated by eqs. 9–11, the destinations are
    ///   sorted by activity (descending; ties: IMA before virtual, then lower node index) and
    ///   become the new origins, and `best` points at d* among them.
    /// - Δl_max and Δφ_max are floored at [`MIN_DELTA_L_MAX_M`] and [`MIN_DELTA_PHI_MAX_RAD`].
    /// - The sensor model P(v | d) = MATCH(d), clamped at 0 from below (a negative ε_M would
    ///   otherwise give the virtual destination a negative likelihood).
    /// - Fallback: if every P''(d) is 0 (or the sum is not finite — only through underflow
    ///   or non-finite inputs; with the floored Gaussians and normalized origin activities it
    ///   needs every MATCH to be 0) the activities are uniform over D times MATCH, i.e.
    ///   MATCH(d) / Σ MATCH, or exactly uniform 1/|D| when every MATCH is 0.
    /// - Without the Markov update (`params.markov == false`) d* is the IMA destination with
    ///   the highest MATCH (ties: lower node index, then higher activity); the activities are
    ///   still computed and reported.
    ///
    /// # Panics
    /// Only on an inconsistent state set by hand: no origins at all, or an origin whose node
    /// is outside the map. A `best` outside `origins` falls back to the highest-activity
    /// origin.
    pub fn update(&mut self, a: &Displacement, observations: &[Observation]) -> Step {
        assert!(
            !self.origins.is_empty(),
            "Localizer::update: no origins (the state must hold at least one hypothesis)"
        );
        for o in &self.origins {
            assert!(
                o.node < self.nodes.len(),
                "Localizer::update: origin node {} is out of range (the map has {} nodes)",
                o.node,
                self.nodes.len()
            );
        }
        let eps_m = self.params.epsilon_m;

        // o*: the previous winner (or, if `best` was set out of range, the most active origin).
        let o_star = match self.origins.get(self.best) {
            Some(o) => *o,
            None => *self
                .origins
                .iter()
                .min_by(|x, y| activity_order(x, y))
                .expect("origins is not empty"),
        };

        // Table 3, lines 1–2: the location given by o* plus odometry, and d_0 closest to it.
        let (x_star, y_star, _) = reached_pose(&self.nodes[o_star.node], o_star.heading_rad, a);
        let d0 = self.nearest_node(x_star, y_star);

        // Line 4: the IMA destinations.
        let mut destinations: Vec<Hypothesis> = observations
            .iter()
            .filter(|ob| ob.node < self.nodes.len() && ob.match_value > eps_m)
            .map(|ob| Hypothesis {
                node: ob.node,
                heading_rad: ob.heading_rad,
                match_value: ob.match_value,
                activity: 0.0,
                virtual_dest: false,
            })
            .collect();

        // Line 5: no IMA destination: return d_0, state unchanged.
        if destinations.is_empty() {
            return Step {
                node: d0,
                heading_rad: a.odometry_heading_rad,
                match_value: 0.0,
                virtual_node: d0,
                reset_odometry: false,
                heading_reset_rad: None,
                destinations: Vec::new(),
            };
        }

        // The virtual destination, treated like the others.
        destinations.push(Hypothesis {
            node: d0,
            heading_rad: a.odometry_heading_rad,
            match_value: eps_m,
            activity: 0.0,
            virtual_dest: true,
        });

        // Line 6: Δl, Δφ for every (d, o), and their maxima.
        let reached: Vec<(f64, f64, f64)> = self
            .origins
            .iter()
            .map(|o| reached_pose(&self.nodes[o.node], o.heading_rad, a))
            .collect();
        let n_o = self.origins.len();
        let mut delta_l_m = Vec::with_capacity(destinations.len() * n_o);
        let mut delta_phi_rad = Vec::with_capacity(destinations.len() * n_o);
        let mut delta_l_max_m: f64 = 0.0;
        let mut delta_phi_max_rad: f64 = 0.0;
        for d in &destinations {
            let q_d = &self.nodes[d.node];
            for &(x_a, y_a, phi_a) in &reached {
                let dl = (q_d.x_m - x_a).hypot(q_d.y_m - y_a);
                let dphi = wrap_angle_rad(d.heading_rad - phi_a);
                delta_l_max_m = delta_l_max_m.max(dl);
                delta_phi_max_rad = delta_phi_max_rad.max(dphi.abs());
                delta_l_m.push(dl);
                delta_phi_rad.push(dphi);
            }
        }
        let sigma_l_m = delta_l_max_m.max(MIN_DELTA_L_MAX_M);
        let sigma_phi_rad = delta_phi_max_rad.max(MIN_DELTA_PHI_MAX_RAD);

        // Lines 7–8: P(d|o,a) (eq. 6), P' (eq. 9), P'' (eq. 10).
        let mut p2 = Vec::with_capacity(destinations.len());
        for (i, d) in destinations.iter().enumerate() {
            let p1: f64 = self
                .origins
                .iter()
                .enumerate()
                .map(|(j, o)| {
                    let k = i * n_o + j;
                    gaussian_density(delta_l_m[k], sigma_l_m)
                        * gaussian_density(delta_phi_rad[k], sigma_phi_rad)
                        * o.activity
                })
                .sum();
            p2.push(d.match_value.max(0.0) * p1);
        }

        // Line 9: normalize (eq. 11), with the fallback.
        let sum_p2: f64 = p2.iter().sum();
        if sum_p2 > 0.0 && sum_p2.is_finite() {
            for (d, p) in destinations.iter_mut().zip(&p2) {
                d.activity = p / sum_p2;
            }
        } else {
            let sum_match: f64 = destinations.iter().map(|d| d.match_value.max(0.0)).sum();
            let n = destinations.len() as f64;
            for d in &mut destinations {
                d.activity = if sum_match > 0.0 && sum_match.is_finite() {
                    d.match_value.max(0.0) / sum_match
                } else {
                    1.0 / n
                };
            }
        }

        destinations.sort_by(activity_order);

        // The winner d*.
        let best = if self.params.markov {
            0
        } else {
            let mut best: Option<usize> = None;
            for (i, d) in destinations.iter().enumerate() {
                if d.virtual_dest {
                    continue;
                }
                best = match best {
                    None => Some(i),
                    Some(b) => {
                        let cur = &destinations[b];
                        let better = d.match_value > cur.match_value
                            || (d.match_value == cur.match_value && d.node < cur.node);
                        Some(if better { i } else { b })
                    }
                };
            }
            best.expect("there is at least one IMA destination")
        };
        let winner = destinations[best];

        // Lines 10–12: the resets, and O ← D.
        let heading_reset_rad =
            (winner.match_value > self.params.epsilon_phi).then_some(winner.heading_rad);
        self.origins.clone_from(&destinations);
        self.best = best;

        Step {
            node: winner.node,
            heading_rad: winner.heading_rad,
            match_value: winner.match_value,
            virtual_node: d0,
            reset_odometry: true,
            heading_reset_rad,
            destinations,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn node(id: &str, x_m: f64, y_m: f64) -> Node {
        Node {
            id: id.to_string(),
            x_m,
            y_m,
        }
    }

    fn params(epsilon_m: f64, epsilon_phi: f64, markov: bool) -> Params {
        Params {
            epsilon_m,
            epsilon_phi,
            markov,
        }
    }

    fn obs(node: usize, match_value: f64, heading_rad: f64) -> Observation {
        Observation {
            node,
            match_value,
            heading_rad,
        }
    }

    fn disp(forward_m: f64, left_m: f64, dyaw_rad: f64, odometry_heading_rad: f64) -> Displacement {
        Displacement {
            forward_m,
            left_m,
            dyaw_rad,
            odometry_heading_rad,
        }
    }

    fn origin(node: usize, heading_rad: f64, activity: f64) -> Hypothesis {
        Hypothesis {
            node,
            heading_rad,
            match_value: 0.9,
            activity,
            virtual_dest: false,
        }
    }

    fn assert_close(got: f64, want: f64, tol: f64, what: &str) {
        assert!(
            (got - want).abs() <= tol,
            "{what}: got {got:.17}, want {want:.17}"
        );
    }

    /// The activities sum to 1, are finite and non-negative, and are sorted descending.
    fn assert_normalized_sorted(step: &Step) {
        let sum: f64 = step.destinations.iter().map(|d| d.activity).sum();
        assert_close(sum, 1.0, 1e-12, "sum of activities");
        for w in step.destinations.windows(2) {
            assert!(
                w[0].activity >= w[1].activity,
                "not sorted: {:?}",
                step.destinations
            );
        }
        for d in &step.destinations {
            assert!(
                d.activity.is_finite() && d.activity >= 0.0,
                "bad activity {d:?}"
            );
        }
    }

    /// (a) The hand-worked example; every number below was computed independently with
    /// python3 (math.hypot / math.exp, not this module).
    #[test]
    fn hand_worked_example() {
        // Map: N0 (0,0), N1 (2,0), N2 (2,2), N3 (0,2). ε_M = 0.4, ε_φ = 0.7, Markov on.
        let nodes = vec![
            node("N0", 0.0, 0.0),
            node("N1", 2.0, 0.0),
            node("N2", 2.0, 2.0),
            node("N3", 0.0, 2.0),
        ];
        let mut loc = Localizer::new(nodes, params(0.4, 0.7, true), 0, 0.0);
        // Origins: oA = N0 heading 0, Act 0.7 (o*); oB = N3 heading −π/2, Act 0.3.
        loc.origins = vec![origin(0, 0.0, 0.7), origin(3, -PI / 2.0, 0.3)];
        loc.best = 0;
        // Displacement: forward 1.8, left 0.3, dyaw 0.1; odometry heading 0.1.
        let a = disp(1.8, 0.3, 0.1, 0.1);
        // Q_a(oA) = (0,0) + R(0)(1.8, 0.3) = (1.8, 0.3), φ_a = 0.1.
        // Q_a(oB) = (0,2) + R(−π/2)(1.8, 0.3) = (0,2) + (0.3, −1.8) = (0.3, 0.2), φ_a = −π/2 + 0.1
        //         = −1.470796.
        // o* = oA → location (1.8, 0.3); distances to N0..N3: 1.824829, 0.360555, 1.711724,
        // 2.475884 → d_0 = N1 (heading 0.1, MATCH 0.4).
        // Observations: N1 0.8 @ 0.05, N2 0.6 @ 1.0, N0 0.3 @ 0.2 (≤ ε_M: dropped), N3 0.45 @ −1.2.
        let observations = [
            obs(1, 0.8, 0.05),
            obs(2, 0.6, 1.0),
            obs(0, 0.3, 0.2),
            obs(3, 0.45, -1.2),
        ];
        // D: d1 = N1 (IMA, 0.8, 0.05), d2 = N2 (0.6, 1.0), d3 = N3 (0.45, −1.2), dv = N1 (virtual, 0.4, 0.1).
        //
        // Δl, Δφ (d, o):
        //   d1,oA: |(2,0)−(1.8,0.3)| = √0.13 = 0.360555128   Δφ = 0.05 − 0.1 = −0.05
        //   d1,oB: |(2,0)−(0.3,0.2)| = √2.93 = 1.711724277   Δφ = 0.05 + 1.470796 = 1.520796327
        //   d2,oA: |(2,2)−(1.8,0.3)| = √2.93 = 1.711724277   Δφ = 1.0 − 0.1 = 0.9
        //   d2,oB: |(2,2)−(0.3,0.2)| = √6.13 = 2.475883681   Δφ = 1.0 + 1.470796 = 2.470796327
        //   d3,oA: |(0,2)−(1.8,0.3)| = √6.13 = 2.475883681   Δφ = −1.2 − 0.1 = −1.3
        //   d3,oB: |(0,2)−(0.3,0.2)| = √3.33 = 1.824828759   Δφ = −1.2 + 1.470796 = 0.270796327
        //   dv,oA: 0.360555128                               Δφ = 0.1 − 0.1 = 0
        //   dv,oB: 1.711724277                               Δφ = 0.1 + 1.470796 = 1.570796327
        // Δl_max = 2.475883681 m, Δφ_max = 2.470796327 rad (d2,oB).
        //
        // g(v, s) = exp(−v²/(2s²)) / (√(2π) s):
        //   g_l(0.360555) = 0.159431726   g_l(1.711724) = 0.126878608
        //   g_l(2.475884) = 0.097731055   g_l(1.824829) = 0.122805814
        //   g_φ(−0.05) = 0.161429981      g_φ(1.520796) = 0.133600078   g_φ(0.9) = 0.151099020
        //   g_φ(2.470796) = 0.097932283   g_φ(−1.3) = 0.140591898       g_φ(0.270796) = 0.160496205
        //   g_φ(0) = 0.161463038          g_φ(1.570796) = 0.131919306
        // P(d|o,a) = g_l·g_φ:
        //   d1: oA 0.025737060468753611, oB 0.016950991972470214
        //   d2: oA 0.019171233374303660, oB 0.0095710253267421927
        //   d3: oA 0.013740194582601386, oB 0.019709867174137263
        //   dv: oA 0.025742330819572029, oB 0.016737737954298830
        let p_d_o = [
            [0.02573706046875361, 0.016950991972470214],
            [0.01917123337430366, 0.009571025326742193],
            [0.013740194582601386, 0.019709867174137263],
            [0.02574233081957203, 0.01673773795429883],
        ];
        // P' = 0.7·P(d|oA) + 0.3·P(d|oB):
        //   d1 0.023101239919868590, d2 0.016291170960035219, d3 0.015531096360062148,
        //   dv 0.023040952959990067
        let p1 = [
            0.02310123991986859,
            0.01629117096003522,
            0.015531096360062148,
            0.023040952959990067,
        ];
        for (row, want) in p_d_o.iter().zip(p1) {
            assert_close(
                0.7 * row[0] + 0.3 * row[1],
                want,
                1e-15,
                "the literals' own P' arithmetic",
            );
        }
        // P'' = MATCH·P':
        //   d1 0.8·P' = 0.018480991935894874, d2 0.6·P' = 0.0097747025760211315,
        //   d3 0.45·P' = 0.0069889933620279664, dv 0.4·P' = 0.0092163811839960277
        // Σ P'' = 0.044461069057940006
        // Act = P''/Σ: d1 0.41566683679627980, d2 0.21984857276560543,
        //              d3 0.15719355179966929, dv 0.20729103863844534
        let step = loc.update(&a, &observations);
        assert_normalized_sorted(&step);
        assert_eq!(step.virtual_node, 1);
        let want = [
            (1, false, 0.8, 0.05, 0.4156668367962798),
            (2, false, 0.6, 1.0, 0.21984857276560543),
            (1, true, 0.4, 0.1, 0.20729103863844534),
            (3, false, 0.45, -1.2, 0.1571935517996693),
        ];
        assert_eq!(step.destinations.len(), want.len());
        for (d, &(n, v, m, h, act)) in step.destinations.iter().zip(&want) {
            assert_eq!((d.node, d.virtual_dest), (n, v), "{:?}", step.destinations);
            assert_eq!(d.match_value, m);
            assert_eq!(d.heading_rad, h);
            assert_close(d.activity, act, 1e-9, "activity");
        }
        // Winner d1 = N1, MATCH 0.8 > ε_φ = 0.7 → heading reset to 0.05.
        assert_eq!(step.node, 1);
        assert_eq!(step.heading_rad, 0.05);
        assert_eq!(step.match_value, 0.8);
        assert!(step.reset_odometry);
        assert_eq!(step.heading_reset_rad, Some(0.05));
        // O ← D, best = d*.
        assert_eq!(loc.origins, step.destinations);
        assert_eq!(loc.best, 0);
    }

    /// (b) No observation above ε_M (none at all, or one exactly at ε_M): d_0, no reset, state kept.
    #[test]
    fn no_ima_destination_returns_d0_and_keeps_state() {
        for markov in [true, false] {
            let nodes = vec![
                node("A", 0.0, 0.0),
                node("B", 1.0, 0.0),
                node("C", 2.0, 0.0),
            ];
            let mut loc = Localizer::new(nodes, params(0.5, 0.7, markov), 0, 0.0);
            loc.origins = vec![origin(0, 0.0, 0.6), origin(2, PI, 0.4)];
            loc.best = 0;
            let before = loc.origins.clone();
            let a = disp(1.1, 0.0, 0.2, 0.3);
            for observations in [
                vec![],
                vec![obs(1, 0.5, 0.0), obs(2, 0.2, 1.0), obs(7, 0.9, 0.0)],
            ] {
                let step = loc.update(&a, &observations);
                assert_eq!(step.node, 1, "d_0 is the node closest to (1.1, 0)");
                assert_eq!(step.virtual_node, 1);
                assert_eq!(step.heading_rad, 0.3, "the odometry's heading");
                assert_eq!(step.match_value, 0.0);
                assert!(!step.reset_odometry);
                assert_eq!(step.heading_reset_rad, None);
                assert!(step.destinations.is_empty());
                assert_eq!(loc.origins, before);
                assert_eq!(loc.best, 0);
            }
        }
    }

    /// (c) The heading reset needs MATCH(d*) > ε_φ strictly; the odometry reset happens anyway.
    #[test]
    fn heading_reset_only_above_epsilon_phi() {
        for markov in [true, false] {
            for (m, want) in [(0.69, None), (0.7, None), (0.71, Some(0.25))] {
                let nodes = vec![node("A", 0.0, 0.0), node("B", 1.0, 0.0)];
                let mut loc = Localizer::new(nodes, params(0.3, 0.7, markov), 0, 0.0);
                let step = loc.update(&disp(1.0, 0.0, 0.0, 0.2), &[obs(1, m, 0.25)]);
                assert_eq!(step.node, 1);
                assert!(!loc.origins[loc.best].virtual_dest);
                assert_eq!(step.match_value, m);
                assert!(step.reset_odometry);
                assert_eq!(step.heading_reset_rad, want, "MATCH {m}, markov {markov}");
            }
        }
        // A virtual winner (MATCH = ε_M) resets the heading only if ε_M > ε_φ.
        for (eps_phi, want) in [(0.5, None), (0.3, Some(0.2))] {
            let nodes = vec![
                node("A", 0.0, 0.0),
                node("B", 1.0, 0.0),
                node("C", 9.0, 0.0),
            ];
            let mut loc = Localizer::new(nodes, params(0.5, eps_phi, true), 0, 0.0);
            let step = loc.update(&disp(1.0, 0.0, 0.0, 0.2), &[obs(2, 0.51, 3.0)]);
            assert!(
                loc.origins[loc.best].virtual_dest,
                "{:?}",
                step.destinations
            );
            assert_eq!((step.node, step.match_value), (1, 0.5));
            assert_eq!(step.heading_reset_rad, want);
        }
    }

    /// (d) Perceptual aliasing: two far-apart nodes match equally; odometry points at one.
    #[test]
    fn perceptual_aliasing_resolved_by_odometry() {
        let nodes: Vec<Node> = (0..10)
            .map(|i| node(&format!("N{i}"), i as f64, 0.0))
            .collect();
        let a = disp(9.0, 0.0, 0.0, 0.0); // from N0 heading 0 to (9, 0) = N9
        for (m2, m9) in [(0.9, 0.9), (0.91, 0.9)] {
            let observations = [obs(2, m2, 0.0), obs(9, m9, 0.0)];
            let mut markov = Localizer::new(nodes.clone(), params(0.5, 0.7, true), 0, 0.0);
            let step = markov.update(&a, &observations);
            assert_normalized_sorted(&step);
            assert_eq!(step.virtual_node, 9);
            assert_eq!(
                step.node, 9,
                "Markov follows the odometry: {:?}",
                step.destinations
            );
            assert!(!step.destinations[0].virtual_dest);
            assert_eq!(markov.best, 0);

            let mut plain = Localizer::new(nodes.clone(), params(0.5, 0.7, false), 0, 0.0);
            let step = plain.update(&a, &observations);
            assert_eq!(
                step.node, 2,
                "without Markov: highest MATCH, tie → lower node index"
            );
            assert_eq!(step.match_value, m2);
            let b = plain.best;
            assert_eq!(
                (plain.origins[b].node, plain.origins[b].virtual_dest),
                (2, false)
            );
            assert!(b > 0, "N2 is not the most active destination, yet it wins");
        }
    }

    /// (e) One origin, one IMA destination exactly at Q_a with the compass heading = φ_a: every
    /// Δl and Δφ is 0, the maxima are floored, nothing is NaN.
    #[test]
    fn degenerate_step_is_finite() {
        let nodes = vec![node("A", 0.0, 0.0), node("B", 1.0, 0.0)];
        // ε_M = 0: the virtual destination (also at B, heading 0) has likelihood 0 → Act(B) = 1.
        let mut loc = Localizer::new(nodes.clone(), params(0.0, 0.7, true), 0, 0.0);
        let step = loc.update(&disp(1.0, 0.0, 0.0, 0.0), &[obs(1, 0.9, 0.0)]);
        assert_normalized_sorted(&step);
        assert_eq!(step.node, 1);
        assert_eq!(step.destinations[0].activity, 1.0);
        assert!(!step.destinations[0].virtual_dest);
        assert_eq!(step.destinations[1].activity, 0.0);
        // ε_M = 0.3: same geometry, so only MATCH decides: 0.9 / 1.2 = 0.75 and 0.3 / 1.2 = 0.25.
        let mut loc = Localizer::new(nodes, params(0.3, 0.7, true), 0, 0.0);
        let step = loc.update(&disp(1.0, 0.0, 0.0, 0.0), &[obs(1, 0.9, 0.0)]);
        assert_normalized_sorted(&step);
        assert_close(step.destinations[0].activity, 0.75, 1e-12, "IMA");
        assert_close(step.destinations[1].activity, 0.25, 1e-12, "virtual");
        // Every Δl = 0 but the virtual destination's heading (odometry 0.2) is 0.2 rad off φ_a:
        // Δl_max is floored, Δφ_max = 0.2, g_φ(0.2)/g_φ(0) = exp(−1/2) = 0.606530660 (python3), so
        // Act(IMA) = 0.9 / (0.9 + 0.3·0.606530660) = 0.83182434396358029,
        // Act(virtual) = 0.16817565603641962 (not the 0.75 / 0.25 of a MATCH-only fallback).
        let mut loc = Localizer::new(
            vec![node("A", 0.0, 0.0), node("B", 1.0, 0.0)],
            params(0.3, 0.7, true),
            0,
            0.0,
        );
        let step = loc.update(&disp(1.0, 0.0, 0.0, 0.2), &[obs(1, 0.9, 0.0)]);
        assert_normalized_sorted(&step);
        assert_close(
            step.destinations[0].activity,
            0.8318243439635803,
            1e-9,
            "IMA",
        );
        assert_close(
            step.destinations[1].activity,
            0.16817565603641962,
            1e-9,
            "virtual",
        );
    }

    /// (f) A destination at +179° against φ_a = −179° is 2° off, not 358°.
    #[test]
    fn headings_wrap() {
        let deg = f64::to_radians;
        assert_close(
            wrap_angle_rad(deg(179.0) - deg(-179.0)),
            deg(-2.0),
            1e-12,
            "wrap",
        );
        assert_close(
            wrap_angle_rad(deg(-179.0) - deg(179.0)),
            deg(2.0),
            1e-12,
            "wrap",
        );
        assert_eq!(wrap_angle_rad(PI), PI);
        assert_eq!(wrap_angle_rad(-PI), PI);
        assert_close(wrap_angle_rad(3.0 * TAU + 0.5), 0.5, 1e-12, "wrap");

        // N0 (0,0) origin, heading −179°, no motion: φ_a = −179°, Q_a = N0, d_0 = N0.
        // N1 (1,0) seen at +179° (Δφ = −2° = −0.034906585), N2 (−1,0) seen at −170°
        // (Δφ = 9° = 0.157079633); both MATCH 0.8, Δl = 1; virtual N0: Δl = 0, Δφ = 0, MATCH 0.4.
        // Δl_max = 1, Δφ_max = 0.157079633 (python3):
        //   g_l(1) = 0.24197072451914337, g_l(0) = 0.3989422804014327
        //   g_φ(−2°) = 2.4778035352674159, g_φ(9°) = 1.5404334756299578, g_φ(0) = 2.5397454373696391
        //   P'' = 0.8·0.59955591664475139 = 0.47964473331580115 (N1),
        //         0.8·0.37273980417172309 = 0.29819184333737847 (N2),
        //         0.4·1.013211836423378   = 0.40528473456935121 (virtual N0)
        //   Act = 0.40540621554705969 (N1), 0.34255551880015295 (N0), 0.25203826565278747 (N2)
        // (Unwrapped, N1's Δφ would be 358° and N1 would come last.)
        let nodes = vec![
            node("N0", 0.0, 0.0),
            node("N1", 1.0, 0.0),
            node("N2", -1.0, 0.0),
        ];
        let mut loc = Localizer::new(nodes, params(0.4, 0.9, true), 0, deg(-179.0));
        let step = loc.update(
            &disp(0.0, 0.0, 0.0, deg(-179.0)),
            &[obs(2, 0.8, deg(-170.0)), obs(1, 0.8, deg(179.0))],
        );
        assert_normalized_sorted(&step);
        let got: Vec<(usize, bool)> = step
            .destinations
            .iter()
            .map(|d| (d.node, d.virtual_dest))
            .collect();
        assert_eq!(got, vec![(1, false), (0, true), (2, false)]);
        for (d, want) in step.destinations.iter().zip([
            0.4054062155470597,
            0.34255551880015295,
            0.2520382656527875,
        ]) {
            assert_close(d.activity, want, 1e-9, "activity");
        }
        assert_eq!(step.node, 1);
        assert_eq!(step.heading_reset_rad, None, "0.8 ≤ ε_φ = 0.9");
    }

    /// Ties in activity: IMA before virtual, then the lower node index (not input order).
    #[test]
    fn ties_are_deterministic() {
        let h = |node, activity, virtual_dest| Hypothesis {
            node,
            heading_rad: 0.0,
            match_value: 0.5,
            activity,
            virtual_dest,
        };
        assert_eq!(
            activity_order(&h(5, 0.5, false), &h(1, 0.5, true)),
            Ordering::Less
        );
        assert_eq!(
            activity_order(&h(1, 0.5, true), &h(5, 0.5, false)),
            Ordering::Greater
        );
        assert_eq!(
            activity_order(&h(1, 0.5, false), &h(5, 0.5, false)),
            Ordering::Less
        );
        assert_eq!(
            activity_order(&h(9, 0.6, true), &h(1, 0.5, false)),
            Ordering::Less
        );

        // Symmetric geometry: from N0 (0,0) heading 0, 1 m forward → (1,0) = N3 = d_0;
        // N1 (1,1) and N2 (1,−1) are both 1 m away and match equally → exactly equal activities.
        let nodes = vec![
            node("N0", 0.0, 0.0),
            node("N1", 1.0, 1.0),
            node("N2", 1.0, -1.0),
            node("N3", 1.0, 0.0),
        ];
        for markov in [true, false] {
            let mut loc = Localizer::new(nodes.clone(), params(0.1, 0.95, markov), 0, 0.0);
            let step = loc.update(
                &disp(1.0, 0.0, 0.0, 0.0),
                &[obs(2, 0.9, 0.0), obs(1, 0.9, 0.0)],
            );
            assert_normalized_sorted(&step);
            assert_eq!(step.destinations[0].activity, step.destinations[1].activity);
            let got: Vec<(usize, bool)> = step
                .destinations
                .iter()
                .map(|d| (d.node, d.virtual_dest))
                .collect();
            assert_eq!(got, vec![(1, false), (2, false), (3, true)]);
            assert_eq!(step.node, 1);
            assert_eq!(loc.best, 0);
        }
    }

    /// The virtual destination is its own hypothesis even on an IMA destination's node.
    #[test]
    fn virtual_destination_shares_a_node() {
        let nodes = vec![node("A", 0.0, 0.0), node("B", 1.0, 0.0)];
        let mut loc = Localizer::new(nodes, params(0.3, 0.7, true), 0, 0.0);
        let step = loc.update(&disp(1.0, 0.0, 0.1, 0.15), &[obs(1, 0.8, 0.4)]);
        assert_eq!(step.destinations.len(), 2);
        let v: Vec<&Hypothesis> = step
            .destinations
            .iter()
            .filter(|d| d.virtual_dest)
            .collect();
        assert_eq!(v.len(), 1);
        assert_eq!(
            (v[0].node, v[0].heading_rad, v[0].match_value),
            (1, 0.15, 0.3)
        );
        assert_eq!(step.virtual_node, 1);
    }

    /// Without the Markov update the IMA destination with the highest MATCH wins even when
    /// the virtual destination is the most active one.
    #[test]
    fn without_markov_the_virtual_destination_never_wins() {
        let nodes = vec![
            node("A", 0.0, 0.0),
            node("B", 1.0, 0.0),
            node("C", 9.0, 0.0),
        ];
        let mut loc = Localizer::new(nodes, params(0.5, 0.7, false), 0, 0.0);
        let step = loc.update(&disp(1.0, 0.0, 0.0, 0.0), &[obs(2, 0.51, 3.0)]);
        assert!(
            step.destinations[0].virtual_dest,
            "the virtual one is the most active"
        );
        assert_eq!(
            (step.node, step.match_value, step.heading_rad),
            (2, 0.51, 3.0)
        );
        assert_eq!(loc.best, 1);
        assert_eq!(loc.origins[1].node, 2);
        assert!(step.reset_odometry);
    }

    /// All P'' = 0 (MATCH 0 everywhere, only with ε_M < 0): uniform activities, no NaN.
    #[test]
    fn all_zero_likelihoods_fall_back_to_uniform() {
        let nodes = vec![node("A", 0.0, 0.0), node("B", 1.0, 0.0)];
        let mut loc = Localizer::new(nodes, params(-0.5, 0.7, true), 0, 0.0);
        let step = loc.update(&disp(1.0, 0.0, 0.0, 0.0), &[obs(1, 0.0, 0.0)]);
        assert_normalized_sorted(&step);
        for d in &step.destinations {
            assert_eq!(d.activity, 0.5);
        }
        assert_eq!(step.node, 1);
        assert!(!step.destinations[0].virtual_dest);
    }

    /// A one-node map, observations of unknown nodes, a `best` out of range: no panic.
    #[test]
    fn small_and_odd_inputs() {
        let mut loc = Localizer::new(vec![node("only", 3.0, 4.0)], params(0.5, 0.7, true), 0, 1.0);
        let step = loc.update(&disp(0.0, 0.0, 0.0, 1.0), &[]);
        assert_eq!((step.node, step.reset_odometry), (0, false));
        let step = loc.update(
            &disp(0.5, 0.0, 0.0, 1.0),
            &[obs(0, 0.9, 1.1), obs(4, 0.99, 0.0)],
        );
        assert_normalized_sorted(&step);
        assert_eq!(step.destinations.len(), 2, "the unknown node 4 is ignored");
        assert_eq!((step.node, step.heading_reset_rad), (0, Some(1.1)));
        loc.best = 17;
        let step = loc.update(&disp(0.5, 0.0, 0.0, 1.1), &[obs(0, 0.8, 1.2)]);
        assert_normalized_sorted(&step);
        assert!(loc.best < loc.origins.len());
    }

    /// Two steps: the first step's destinations are the second step's origins.
    #[test]
    fn destinations_become_origins() {
        let nodes: Vec<Node> = (0..5)
            .map(|i| node(&format!("N{i}"), i as f64, 0.0))
            .collect();
        let mut loc = Localizer::new(nodes, params(0.4, 0.7, true), 0, 0.0);
        let s1 = loc.update(
            &disp(1.0, 0.0, 0.0, 0.0),
            &[obs(1, 0.8, 0.0), obs(4, 0.8, 0.0)],
        );
        assert_eq!(s1.node, 1);
        assert_eq!(loc.origins, s1.destinations);
        let s2 = loc.update(
            &disp(1.0, 0.0, 0.0, 0.0),
            &[obs(2, 0.8, 0.0), obs(4, 0.8, 0.0)],
        );
        assert_normalized_sorted(&s2);
        assert_eq!(
            s2.node, 2,
            "o* = N1, so d_0 = N2 and N2 wins: {:?}",
            s2.destinations
        );
        assert_eq!(s2.virtual_node, 2);
    }

    #[test]
    #[should_panic(expected = "start node 3 is out of range")]
    fn new_rejects_an_unknown_start_node() {
        let _ = Localizer::new(vec![node("A", 0.0, 0.0)], params(0.5, 0.7, true), 3, 0.0);
    }
}
