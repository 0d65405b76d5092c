//! An indoor floor plan and a renderer for it (seed 003's office laboratory, entry and
//! corridor): vertical surfaces (walls, furniture sides, doors, windows) with a texture each,
//! a floor and a ceiling, people as upright cylinders, seen through a level pinhole camera at
//! robot height. 2.5-D ray casting: one ray per image column (per sub-column when
//! supersampled), every surface it crosses sorted by distance, then per pixel row the nearest
//! surface whose height span contains the ray's height at that distance.
//!
//! Frames: every coordinate is in `map` (metres, x right, y up in the plan, z up from the
//! floor). Distances along a camera ray are measured perpendicular to the image plane, so
//! straight edges stay straight in the image.
//!
//! Conventions of the textures (private to this module, documented so that hand-made plans
//! can use them): a `Look::Furniture` surface carries its furniture kind in the low 4 bits of
//! `seed` (1 desk, 2 monitor, 3 cupboard, 4 shelves with books, 5 radiator, 6 chair seat,
//! 7 chair back, 8 notice board; anything else draws as shelves) and the id of its box in `seed >> 6`;
//! the faces of one box run counter-clockwise (interior on the left of a → b), and a box
//! lower than the camera shows its top where a ray crosses it. A chair's backrest is on the
//! side `seed & 3` (0 +x, 1 +y, 2 −x, 3 −y).

use std::path::Path;

/// What a surface looks like (its texture is a deterministic function of `seed`, the position
/// along the surface and the height).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Look {
    /// Painted wall with posters, pictures, switches, skirting: varied.
    Wall,
    /// Corridor wall: plain, few features (the seed's hard case).
    Plain,
    /// Furniture side (desk, cupboard, shelves with books): strong vertical structure.
    Furniture,
    /// A door leaf (panels, handle).
    Door,
    /// A window: bright, with frame bars.
    Window,
}

/// A vertical rectangle standing on the floor plan's segment a → b, from `bottom_m` to
/// `top_m` above the floor.
#[derive(Debug, Clone, PartialEq)]
pub struct Surface {
    pub a: [f64; 2],
    pub b: [f64; 2],
    pub bottom_m: f64,
    pub top_m: f64,
    pub look: Look,
    pub seed: u64,
}

/// A door: a leaf that is drawn closed (filling a → b) or open (turned 90° about `a`, into
/// the side given by `opens_left` seen from a towards b). The wall around it has a gap a → b.
#[derive(Debug, Clone, PartialEq)]
pub struct Door {
    pub id: String,
    pub a: [f64; 2],
    pub b: [f64; 2],
    pub opens_left: bool,
    pub seed: u64,
}

/// A movable chair (a box of surfaces, drawn at its place).
#[derive(Debug, Clone, PartialEq)]
pub struct Chair {
    pub x_m: f64,
    pub y_m: f64,
    pub seed: u64,
}

/// A topological node of the plan (the seed's fig. 13a / 18 numbering, from 1).
#[derive(Debug, Clone, PartialEq)]
pub struct PlanNode {
    pub id: String,
    pub x_m: f64,
    pub y_m: f64,
    /// Which area it is in: "lab", "entry" or "corridor".
    pub area: &'static str,
}

#[derive(Debug, Clone, PartialEq)]
pub struct FloorPlan {
    /// Fixed surfaces (walls with the door gaps, furniture, windows).
    pub surfaces: Vec<Surface>,
    pub doors: Vec<Door>,
    pub chairs: Vec<Chair>,
    pub nodes: Vec<PlanNode>,
    pub ceiling_m: f64,
}

/// A person: an upright cylinder.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Person {
    pub x_m: f64,
    pub y_m: f64,
    pub radius_m: f64,
    pub height_m: f64,
    /// Grey level of the clothes, 0..=255.
    pub shade: f32,
}

/// The camera: at (x_m, y_m) in map, `height_m` above the floor, looking horizontally along
/// `yaw_rad` (CCW from map +x), square pixels, `hfov_deg` across the image width.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct View {
    pub x_m: f64,
    pub y_m: f64,
    pub yaw_rad: f64,
    pub height_m: f64,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    pub w: usize,
    pub h: usize,
    pub hfov_deg: f64,
}

/// What varies between renders of the same plan.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneState {
    /// Per door of the plan (same order): open?
    pub doors_open: Vec<bool>,
    /// Chairs moved by (dx, dy) metres from their plan place (per chair; empty = none moved).
    pub chair_moves: Vec<[f64; 2]>,
    pub people: Vec<Person>,
    /// Brightness factor (1 = the plan's light).
    pub gain: f64,
}

impl SceneState {
    /// The plan's default state: every door closed, no chair moved, nobody in view, gain 1.
    pub fn closed(plan: &FloorPlan) -> SceneState {
        SceneState {
            doors_open: vec![false; plan.doors.len()],
            chair_moves: Vec::new(),
            people: Vec::new(),
            gain: 1.0,
        }
    }
}

impl FloorPlan {
    /// The node with this id, if any.
    pub fn node(&self, id: &str) -> Option<&PlanNode> {
        self.nodes.iter().find(|n| n.id == id)
    }
}

// ------------------------------------------------------------------------------------------
// Constants of the plan and the renderer.

/// Height of a door leaf (the wall has a lintel above it).
pub const DOOR_TOP_M: f64 = 2.0;
/// Surfaces whose bottom is above this height are not in the way of `depth_m` (lintels).
const DEPTH_MAX_BOTTOM_M: f64 = 1.8;
/// Only surfaces reaching below this height make a footprint in `wall_segments`.
const FOOTPRINT_MAX_BOTTOM_M: f64 = 0.3;

const K_DESK: u64 = 1;
const K_MONITOR: u64 = 2;
const K_CUPBOARD: u64 = 3;
const K_SHELF: u64 = 4;
const K_RADIATOR: u64 = 5;
const K_SEAT: u64 = 6;
const K_BACKREST: u64 = 7;
const K_BOARD: u64 = 8;
const KIND_MASK: u64 = 0xF;
const BOX_SHIFT: u32 = 6;

/// Chair geometry (m).
const CHAIR_HALF_M: f64 = 0.25;
const SEAT_TOP_M: f64 = 0.45;
const BACK_TOP_M: f64 = 0.9;
const BACK_DEPTH_M: f64 = 0.05;

/// Salt of a wall's texture seen from its right-hand side (so that the two faces of one wall
/// look different).
const SIDE_SALT: u64 = 0x5DEE_CE66_D1CE_4E5B;
/// Direction the daylight comes from (towards the windows on the y = 0 and x = 0 walls).
const LIGHT_FROM: [f64; 2] = [-0.8, -0.6];

// ------------------------------------------------------------------------------------------
// Hashing and noise (deterministic, no dependencies).

#[inline]
fn mix(mut x: u64) -> u64 {
    x ^= x >> 30;
    x = x.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x ^= x >> 27;
    x = x.wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}

#[inline]
fn h1(seed: u64, i: i64) -> u64 {
    mix(seed ^ (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15))
}

#[inline]
fn h2(seed: u64, i: i64, j: i64) -> u64 {
    mix(seed
        ^ (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (j as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F))
}

/// A cheap lattice hash for value noise (one multiply), in [0, 1).
#[inline]
fn lat(seed: u64, i: i64, j: i64) -> f64 {
    let x = (seed ^ (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15))
        .wrapping_add((j as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F));
    let x = (x ^ (x >> 32)).wrapping_mul(0xD6E8_FEB8_6659_FD93);
    ((x >> 40) & 0xFFFF) as f64 * (1.0 / 65536.0)
}

/// The k-th 16-bit field of `h` as a number in [0, 1).
#[inline]
fn u16f(h: u64, k: u32) -> f64 {
    ((h >> (16 * k)) & 0xFFFF) as f64 * (1.0 / 65536.0)
}

/// floor() without the libm call (baseline x86-64 has no SSE4.1 `roundsd`).
#[inline]
fn ffloor(x: f64) -> f64 {
    let t = x as i64 as f64;
    if t > x {
        t - 1.0
    } else {
        t
    }
}

#[inline]
fn smooth(t: f64) -> f64 {
    t * t * (3.0 - 2.0 * t)
}

/// 1-D value noise in [0, 1), lattice spacing 1.
#[inline]
fn noise1(seed: u64, x: f64) -> f64 {
    let xf = ffloor(x);
    let i = xf as i64;
    let s = smooth(x - xf);
    let a = lat(seed, i, 0);
    let b = lat(seed, i + 1, 0);
    a + (b - a) * s
}

/// 2-D value noise in [0, 1), lattice spacing 1.
#[inline]
fn noise2(seed: u64, x: f64, y: f64) -> f64 {
    let (i, fx) = split(x);
    let (j, fy) = split(y);
    let sx = smooth(fx);
    let sy = smooth(fy);
    let r0 = seed.wrapping_add((j as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F));
    let r1 = r0.wrapping_add(0xC2B2_AE3D_27D4_EB4F);
    let c0 = (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    let c1 = c0.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let v00 = fin(r0 ^ c0);
    let v10 = fin(r0 ^ c1);
    let v01 = fin(r1 ^ c0);
    let v11 = fin(r1 ^ c1);
    let a = v00 + (v10 - v00) * sx;
    let b = v01 + (v11 - v01) * sx;
    a + (b - a) * sy
}

/// Integer part (towards −∞) and fraction.
#[inline]
fn split(x: f64) -> (i64, f64) {
    let t = x as i64;
    let t = if (t as f64) > x { t - 1 } else { t };
    (t, x - t as f64)
}

/// Finaliser of the lattice hash: 16 bits as a number in [0, 1).
#[inline]
fn fin(x: u64) -> f64 {
    let x = (x ^ (x >> 31)).wrapping_mul(0xD6E8_FEB8_6659_FD93);
    (x >> 48) as u32 as f64 * (1.0 / 65536.0)
}

/// A small deterministic generator for the plan's layout (splitmix64).
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        mix(self.0)
    }
    /// Uniform in [lo, hi).
    fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * ((self.next() >> 11) as f64 * (1.0 / (1u64 << 53) as f64))
    }
}

// ------------------------------------------------------------------------------------------
// The plan.

fn push_wall(s: &mut Vec<Surface>, a: [f64; 2], b: [f64; 2], look: Look, seed: u64, top_m: f64) {
    s.push(Surface {
        a,
        b,
        bottom_m: 0.0,
        top_m,
        look,
        seed,
    });
}

/// An axis-aligned box of Furniture surfaces, faces counter-clockwise.
fn push_box(s: &mut Vec<Surface>, lo: [f64; 2], hi: [f64; 2], z: [f64; 2], kind: u64, id: u64) {
    let corners = [
        [lo[0], lo[1]],
        [hi[0], lo[1]],
        [hi[0], hi[1]],
        [lo[0], hi[1]],
    ];
    let id = (id >> BOX_SHIFT).max(1);
    for f in 0..4 {
        s.push(Surface {
            a: corners[f],
            b: corners[(f + 1) % 4],
            bottom_m: z[0],
            top_m: z[1],
            look: Look::Furniture,
            seed: (id << BOX_SHIFT) | ((f as u64) << 4) | kind,
        });
    }
}

/// A desk box (0.75 m) along a wall with a monitor box on it, nearer the wall.
fn push_desk(s: &mut Vec<Surface>, rng: &mut Rng, lo: [f64; 2], hi: [f64; 2], along_x: bool) {
    push_box(s, lo, hi, [0.0, 0.75], K_DESK, rng.next());
    let (mlo, mhi) = if along_x {
        let cx = 0.5 * (lo[0] + hi[0]) + rng.range(-0.3, 0.3);
        let wall_side = if lo[1] < 1.0 {
            lo[1] + 0.12
        } else {
            hi[1] - 0.32
        };
        ([cx - 0.26, wall_side], [cx + 0.26, wall_side + 0.2])
    } else {
        let cy = 0.5 * (lo[1] + hi[1]) + rng.range(-0.3, 0.3);
        let wall_side = lo[0] + 0.12;
        ([wall_side, cy - 0.26], [wall_side + 0.2, cy + 0.26])
    };
    push_box(s, mlo, mhi, [0.76, 1.12], K_MONITOR, rng.next());
}

/// The surfaces of a chair standing at (x, y): a seat box and a backrest box.
fn chair_surfaces(ch: &Chair, dx: f64, dy: f64, out: &mut Vec<Surface>) {
    let (x, y) = (ch.x_m + dx, ch.y_m + dy);
    let r = CHAIR_HALF_M;
    let id = mix(ch.seed ^ 0xC4A1);
    push_box(
        out,
        [x - r, y - r],
        [x + r, y + r],
        [0.0, SEAT_TOP_M],
        K_SEAT,
        id,
    );
    let (lo, hi) = match ch.seed & 3 {
        0 => ([x + r - BACK_DEPTH_M, y - r], [x + r, y + r]),
        1 => ([x - r, y + r - BACK_DEPTH_M], [x + r, y + r]),
        2 => ([x - r, y - r], [x - r + BACK_DEPTH_M, y + r]),
        _ => ([x - r, y - r], [x + r, y - r + BACK_DEPTH_M]),
    };
    // The backrest sits 1 mm inside the seat's outline so that the two boxes never share a
    // face at the same distance.
    let lo = [lo[0] + 0.001, lo[1] + 0.001];
    let hi = [hi[0] - 0.001, hi[1] - 0.001];
    push_box(
        out,
        lo,
        hi,
        [SEAT_TOP_M, BACK_TOP_M],
        K_BACKREST,
        mix(id ^ 0xBAC4),
    );
}

/// The seed's rig (section 5): a 6 × 6 m office laboratory (x 0..6, y 0..6) with windows
/// along two sides, desks, a cupboard, shelves and chairs; a 2 × 2 m entry (x 6..8, y 2..4)
/// behind two doors; a 2 × 10 m corridor (x 8..10, y −3..7) with plain walls. 15 nodes:
/// 1–8 in the lab on a 1 m grid (a loop: (2,2) (3,2) (4,2) (4,3) (4,4) (3,4) (2,4) (2,3)),
/// more lab nodes 9, 10 in the entry, 11–15 along the corridor, ~1.5–2 m apart. Textures
/// and furniture placement are drawn from `seed`.
///
/// Node 9 is at (5, 3) in the lab facing the entry door, node 10 at (7, 3) in the entry,
/// nodes 11–15 at x = 9, y = 3, 1.5, 0, −1.5, −2.5 (15 the corridor's south end).
/// `doors[0]` ("lab_entry") fills x = 6, y 2.6..3.4 and opens into the entry along
/// y = 2.6; `doors[1]` ("entry_corridor") fills x = 8, y 2.6..3.4 and opens into the entry
/// along y = 3.4. Two more corridor doors are plain closed features (surfaces). Windows (z
/// 0.9..2.3) on the y = 0 and x = 0 lab walls, ceiling 2.6 m. Every node is at least 0.6 m
/// from furniture (the furniture jitters along its wall with `seed`, at most ±0.15 m).
pub fn bellotto_lab(seed: u64) -> FloorPlan {
    let mut rng = Rng(mix(seed ^ 0xBE11_0770));
    let ceiling_m = 2.6;
    let c = ceiling_m;
    let mut s: Vec<Surface> = Vec::new();
    let dg = (2.6, 3.4); // door gaps in the walls x = 6 and x = 8

    // Lab walls.
    push_wall(&mut s, [0.0, 0.0], [6.0, 0.0], Look::Wall, rng.next(), c);
    push_wall(&mut s, [0.0, 6.0], [0.0, 0.0], Look::Wall, rng.next(), c);
    push_wall(&mut s, [6.0, 6.0], [0.0, 6.0], Look::Wall, rng.next(), c);
    push_wall(&mut s, [6.0, 0.0], [6.0, dg.0], Look::Wall, rng.next(), c);
    push_wall(&mut s, [6.0, dg.1], [6.0, 6.0], Look::Wall, rng.next(), c);
    s.push(Surface {
        a: [6.0, dg.0],
        b: [6.0, dg.1],
        bottom_m: DOOR_TOP_M,
        top_m: c,
        look: Look::Wall,
        seed: rng.next(),
    });
    // Entry walls (the x = 6 pieces above are shared with the lab).
    push_wall(&mut s, [6.0, 2.0], [8.0, 2.0], Look::Wall, rng.next(), c);
    push_wall(&mut s, [8.0, 4.0], [6.0, 4.0], Look::Wall, rng.next(), c);
    // Corridor walls.
    push_wall(&mut s, [8.0, -3.0], [8.0, dg.0], Look::Plain, rng.next(), c);
    push_wall(&mut s, [8.0, dg.1], [8.0, 7.0], Look::Plain, rng.next(), c);
    s.push(Surface {
        a: [8.0, dg.0],
        b: [8.0, dg.1],
        bottom_m: DOOR_TOP_M,
        top_m: c,
        look: Look::Plain,
        seed: rng.next(),
    });
    push_wall(
        &mut s,
        [10.0, 7.0],
        [10.0, -3.0],
        Look::Plain,
        rng.next(),
        c,
    );
    push_wall(
        &mut s,
        [8.0, -3.0],
        [10.0, -3.0],
        Look::Plain,
        rng.next(),
        c,
    );
    push_wall(&mut s, [10.0, 7.0], [8.0, 7.0], Look::Plain, rng.next(), c);
    // Two closed corridor doors, 1 cm in front of their walls (plain features).
    let y0 = rng.range(0.2, 0.6);
    s.push(Surface {
        a: [9.99, y0 + 0.9],
        b: [9.99, y0],
        bottom_m: 0.0,
        top_m: DOOR_TOP_M,
        look: Look::Door,
        seed: rng.next(),
    });
    let x0 = rng.range(8.45, 8.75);
    s.push(Surface {
        a: [x0 + 0.85, 6.99],
        b: [x0, 6.99],
        bottom_m: 0.0,
        top_m: DOOR_TOP_M,
        look: Look::Door,
        seed: rng.next(),
    });

    // Windows, 1 cm in front of the y = 0 and x = 0 lab walls.
    for (lo, hi) in [(0.3, 1.8), (2.25, 3.75), (4.2, 5.7)] {
        s.push(Surface {
            a: [lo, 0.01],
            b: [hi, 0.01],
            bottom_m: 0.9,
            top_m: 2.3,
            look: Look::Window,
            seed: rng.next(),
        });
    }
    for (lo, hi) in [(0.3, 1.8), (2.25, 3.75), (4.2, 5.7)] {
        s.push(Surface {
            a: [0.01, 6.0 - lo],
            b: [0.01, 6.0 - hi],
            bottom_m: 0.9,
            top_m: 2.3,
            look: Look::Window,
            seed: rng.next(),
        });
    }

    // Furniture. `j` jitters positions along the walls only, so the clearances to the nodes
    // (at least 1.2 m to the wall furniture, 0.65 m to the chairs) hold for any seed.
    let mut chairs = Vec::new();
    // South wall: two desks and a radiator under the third window.
    let ja = rng.range(-0.15, 0.15);
    push_desk(&mut s, &mut rng, [0.5 + ja, 0.02], [2.1 + ja, 0.8], true);
    let jb = rng.range(-0.15, 0.15);
    push_desk(&mut s, &mut rng, [2.75 + jb, 0.02], [4.35 + jb, 0.8], true);
    push_box(
        &mut s,
        [4.65, 0.02],
        [5.6, 0.12],
        [0.15, 0.7],
        K_RADIATOR,
        rng.next(),
    );
    chairs.push((1.3 + ja + rng.range(-0.05, 0.05), 1.1, 1u64));
    chairs.push((3.55 + jb + rng.range(-0.05, 0.05), 1.1, 1u64));
    // West wall: a radiator under the first window, a desk.
    push_box(
        &mut s,
        [0.02, 4.3],
        [0.12, 5.4],
        [0.15, 0.7],
        K_RADIATOR,
        rng.next(),
    );
    let jw = rng.range(-0.15, 0.15);
    push_desk(&mut s, &mut rng, [0.02, 1.9 + jw], [0.8, 3.5 + jw], false);
    chairs.push((1.1, 2.7 + jw + rng.range(-0.05, 0.05), 0u64));
    // North wall: cupboard, shelves, a desk.
    let jn = rng.range(-0.15, 0.15);
    push_box(
        &mut s,
        [0.3 + jn, 5.4],
        [1.3 + jn, 5.98],
        [0.0, 1.9],
        K_CUPBOARD,
        rng.next(),
    );
    let js = rng.range(-0.15, 0.15);
    push_box(
        &mut s,
        [1.7 + js, 5.63],
        [3.5 + js, 5.98],
        [0.0, 1.8],
        K_SHELF,
        rng.next(),
    );
    let jc = rng.range(-0.15, 0.15);
    push_desk(&mut s, &mut rng, [3.9 + jc, 5.2], [5.4 + jc, 5.98], true);
    chairs.push((4.65 + jc + rng.range(-0.05, 0.05), 4.9, 3u64));
    // East wall: shelves south of the door, a cupboard north of it.
    let je = rng.range(-0.15, 0.15);
    push_box(
        &mut s,
        [5.63, 0.5 + je],
        [5.98, 1.9 + je],
        [0.0, 1.8],
        K_SHELF,
        rng.next(),
    );
    let jk = rng.range(-0.07, 0.07);
    push_box(
        &mut s,
        [5.4, 4.1 + jk],
        [5.98, 5.0 + jk],
        [0.0, 1.9],
        K_CUPBOARD,
        rng.next(),
    );

    // Notice boards in the entry (so that its views are not blank walls).
    let jb1 = rng.range(-0.2, 0.2);
    push_box(
        &mut s,
        [6.45 + jb1, 3.975],
        [7.45 + jb1, 3.995],
        [0.9, 1.7],
        K_BOARD,
        rng.next(),
    );
    let jb2 = rng.range(-0.15, 0.15);
    push_box(
        &mut s,
        [6.5 + jb2, 2.005],
        [7.2 + jb2, 2.025],
        [1.0, 1.6],
        K_BOARD,
        rng.next(),
    );

    let chairs = chairs
        .into_iter()
        .map(|(x_m, y_m, side)| Chair {
            x_m,
            y_m,
            seed: (rng.next() & !3) | side,
        })
        .collect();

    let doors = vec![
        Door {
            id: "lab_entry".into(),
            a: [6.0, dg.0],
            b: [6.0, dg.1],
            opens_left: false,
            seed: rng.next(),
        },
        Door {
            id: "entry_corridor".into(),
            a: [8.0, dg.1],
            b: [8.0, dg.0],
            opens_left: false,
            seed: rng.next(),
        },
    ];

    let mut nodes = Vec::new();
    let lab_loop = [
        (2.0, 2.0),
        (3.0, 2.0),
        (4.0, 2.0),
        (4.0, 3.0),
        (4.0, 4.0),
        (3.0, 4.0),
        (2.0, 4.0),
        (2.0, 3.0),
        (5.0, 3.0),
    ];
    for (x_m, y_m) in lab_loop {
        nodes.push((x_m, y_m, "lab"));
    }
    nodes.push((7.0, 3.0, "entry"));
    for y_m in [3.0, 1.5, 0.0, -1.5, -2.5] {
        nodes.push((9.0, y_m, "corridor"));
    }
    let nodes = nodes
        .into_iter()
        .enumerate()
        .map(|(i, (x_m, y_m, area))| PlanNode {
            id: (i + 1).to_string(),
            x_m,
            y_m,
            area,
        })
        .collect();

    FloorPlan {
        surfaces: s,
        doors,
        chairs,
        nodes,
        ceiling_m,
    }
}

// ------------------------------------------------------------------------------------------
// Scene assembly (per render: one allocation of the primitive list).

#[derive(Debug, Clone, Copy)]
struct Prim {
    a: [f64; 2],
    e: [f64; 2],
    len: f64,
    /// Unit normal on the left of a → b.
    n: [f64; 2],
    bottom: f64,
    top: f64,
    look: Look,
    seed: u64,
    /// Box id (Furniture only; 0 = not a box face).
    box_id: u64,
    /// Full-height opaque wall: nothing behind it is visible.
    blocks: bool,
}

impl Prim {
    fn new(s: &Surface, ceiling_m: f64) -> Prim {
        let e = [s.b[0] - s.a[0], s.b[1] - s.a[1]];
        let len = (e[0] * e[0] + e[1] * e[1]).sqrt();
        let n = if len > 0.0 {
            [-e[1] / len, e[0] / len]
        } else {
            [0.0, 0.0]
        };
        let box_id = if s.look == Look::Furniture {
            s.seed >> BOX_SHIFT
        } else {
            0
        };
        Prim {
            a: s.a,
            e,
            len,
            n,
            bottom: s.bottom_m,
            top: s.top_m,
            look: s.look,
            seed: s.seed,
            box_id,
            blocks: matches!(s.look, Look::Wall | Look::Plain)
                && s.bottom_m <= 1e-9
                && s.top_m >= ceiling_m - 1e-9,
        }
    }
}

/// The door leaf's surface in the given state.
fn door_surface(d: &Door, open: bool) -> Surface {
    let b = if open {
        let e = [d.b[0] - d.a[0], d.b[1] - d.a[1]];
        let r = if d.opens_left {
            [-e[1], e[0]]
        } else {
            [e[1], -e[0]]
        };
        [d.a[0] + r[0], d.a[1] + r[1]]
    } else {
        d.b
    };
    Surface {
        a: d.a,
        b,
        bottom_m: 0.0,
        top_m: DOOR_TOP_M,
        look: Look::Door,
        seed: d.seed,
    }
}

/// Every vertical surface of the scene in this state (fixed ones, door leaves, chairs).
fn scene_surfaces(plan: &FloorPlan, state: &SceneState) -> Vec<Surface> {
    let mut out = plan.surfaces.clone();
    for (i, d) in plan.doors.iter().enumerate() {
        let open = state.doors_open.get(i).copied().unwrap_or(false);
        out.push(door_surface(d, open));
    }
    for (i, ch) in plan.chairs.iter().enumerate() {
        let mv = state.chair_moves.get(i).copied().unwrap_or([0.0, 0.0]);
        chair_surfaces(ch, mv[0], mv[1], &mut out);
    }
    out
}

#[inline]
fn cross(a: [f64; 2], b: [f64; 2]) -> f64 {
    a[0] * b[1] - a[1] * b[0]
}

/// Ray p + t·d against a segment: (t, s ∈ [0, 1]) if it crosses ahead.
#[inline]
fn ray_segment(p: [f64; 2], d: [f64; 2], pr: &Prim) -> Option<(f64, f64)> {
    let denom = cross(d, pr.e);
    if denom.abs() < 1e-12 {
        return None;
    }
    let ap = [pr.a[0] - p[0], pr.a[1] - p[1]];
    let t = cross(ap, pr.e) / denom;
    if t <= 1e-6 {
        return None;
    }
    let s = cross(ap, d) / denom;
    if !(0.0..=1.0).contains(&s) {
        return None;
    }
    Some((t, s))
}

/// Ray p + t·d against an upright cylinder: the entry t, if ahead.
#[inline]
fn ray_cylinder(p: [f64; 2], d: [f64; 2], c: [f64; 2], r: f64) -> Option<f64> {
    let f = [p[0] - c[0], p[1] - c[1]];
    let a = d[0] * d[0] + d[1] * d[1];
    let b = f[0] * d[0] + f[1] * d[1];
    let cc = f[0] * f[0] + f[1] * f[1] - r * r;
    let disc = b * b - a * cc;
    if disc < 0.0 || a <= 0.0 {
        return None;
    }
    let t = (-b - disc.sqrt()) / a;
    (t > 1e-6).then_some(t)
}

// ------------------------------------------------------------------------------------------
// Public queries.

/// The plan's walls (including closed doors and furniture footprints) as segments, for
/// `environment.json` and for ray casts: (id, a, b).
///
/// Ids: `wall_NN` / `plain_NN` / `furniture_NN` / `door_NN` (index into `plan.surfaces`),
/// the door's own id for `plan.doors`, `chair_K_F` for the seat faces of chair K. Windows and
/// surfaces starting higher than 0.3 m (lintels, monitors) make no footprint.
pub fn wall_segments(plan: &FloorPlan) -> Vec<(String, [f64; 2], [f64; 2])> {
    let mut out = Vec::new();
    for (i, s) in plan.surfaces.iter().enumerate() {
        if s.look == Look::Window || s.bottom_m > FOOTPRINT_MAX_BOTTOM_M {
            continue;
        }
        let name = match s.look {
            Look::Wall => "wall",
            Look::Plain => "plain",
            Look::Furniture => "furniture",
            Look::Door => "door",
            Look::Window => "window",
        };
        out.push((format!("{name}_{i:02}"), s.a, s.b));
    }
    for d in &plan.doors {
        out.push((d.id.clone(), d.a, d.b));
    }
    let mut tmp = Vec::new();
    for (k, ch) in plan.chairs.iter().enumerate() {
        tmp.clear();
        chair_surfaces(ch, 0.0, 0.0, &mut tmp);
        for (f, s) in tmp.iter().take(4).enumerate() {
            out.push((format!("chair_{k}_{f}"), s.a, s.b));
        }
    }
    out
}

/// The distance (m) from (x, y) along `yaw_rad` to the first surface (door state as given):
/// the scene depth the zoom model needs. `None` when nothing is hit within 100 m.
///
/// Counts every surface that starts lower than 1.8 m (walls, furniture, windows, door leaves,
/// chairs where the state puts them) and the people; lintels above the doors do not count.
pub fn depth_m(
    plan: &FloorPlan,
    state: &SceneState,
    x_m: f64,
    y_m: f64,
    yaw_rad: f64,
) -> Option<f64> {
    let p = [x_m, y_m];
    let d = [yaw_rad.cos(), yaw_rad.sin()];
    let mut best = f64::INFINITY;
    for s in scene_surfaces(plan, state) {
        if s.bottom_m >= DEPTH_MAX_BOTTOM_M {
            continue;
        }
        let pr = Prim::new(&s, plan.ceiling_m);
        if let Some((t, _)) = ray_segment(p, d, &pr) {
            best = best.min(t);
        }
    }
    for person in &state.people {
        if let Some(t) = ray_cylinder(p, d, [person.x_m, person.y_m], person.radius_m) {
            best = best.min(t);
        }
    }
    (best <= 100.0).then_some(best)
}

/// Write 8-bit grey pixels (row-major, `w` × `h`) as a binary PGM, for eyeballing renders.
pub fn write_pgm(path: &Path, w: usize, h: usize, pixels: &[u8]) -> std::io::Result<()> {
    let mut bytes = format!("P5\n{w} {h}\n255\n").into_bytes();
    bytes.extend_from_slice(&pixels[..w * h]);
    std::fs::write(path, bytes)
}

// ------------------------------------------------------------------------------------------
// Rendering.

const PERSON_FLAG: u32 = 1 << 31;

/// One surface crossed by a column ray.
#[derive(Debug, Clone, Copy)]
struct Hit {
    /// Perpendicular (image-plane) distance, m.
    t: f64,
    /// Position along the surface from `a`, m.
    u: f64,
    /// Orientation × distance falloff.
    shade: f32,
    /// Texture seed (walls: salted by the side they are seen from).
    seed: u64,
    /// Index into the primitives, or PERSON_FLAG | index into the people.
    src: u32,
    /// A box face seen from inside (the ray left the box through it).
    back: bool,
    /// For a back face: where the ray entered the same box (NaN if unknown).
    t_front: f64,
    /// People: cosine between the cylinder normal and the view direction.
    cos_v: f32,
    /// Walls: the column-constant part of the texture.
    col: WallCol,
}

#[inline]
fn falloff(dist_m: f64) -> f32 {
    1.0 / (1.0 + 0.04 * dist_m as f32)
}

/// One sub-row of the image: its elevation slope (tan of the elevation angle) and the
/// perpendicular distance at which it meets the floor (slope < 0) or the ceiling (> 0).
#[derive(Debug, Clone, Copy)]
struct SubRow {
    m: f64,
    t_floor_ceiling: f64,
}

/// Ceiling-light pools: 1 under a light panel (centred on the odd metres), falling to 0.86
/// between them. A function of the floor-plan point only.
#[inline]
fn light_pool(q: [f64; 2]) -> f32 {
    let lx = q[0] - (2.0 * ffloor((q[0] - 1.0) / 2.0 + 0.5) + 1.0);
    let ly = q[1] - (2.0 * ffloor((q[1] - 1.0) / 2.0 + 0.5) + 1.0);
    let ly = (ly.abs() - 0.6).max(0.0);
    let d2 = (lx * lx + ly * ly) as f32;
    0.86 + 0.14 / (1.0 + 1.5 * d2)
}

#[inline]
fn orient(n_facing: [f64; 2]) -> f32 {
    (0.78 + 0.17 * (n_facing[0] * LIGHT_FROM[0] + n_facing[1] * LIGHT_FROM[1])) as f32
}

struct Ctx<'a> {
    prims: &'a [Prim],
    people: &'a [Person],
    cam: [f64; 2],
    cam_h: f64,
    ceiling: f64,
}

impl Ctx<'_> {
    /// Collect, sort and trim the hits of the column ray cam + t·d.
    fn cast(&self, d: [f64; 2], d_len: f64, hits: &mut Vec<Hit>) {
        hits.clear();
        let p = self.cam;
        for (i, pr) in self.prims.iter().enumerate() {
            let Some((t, s)) = ray_segment(p, d, pr) else {
                continue;
            };
            let left = pr.n[0] * (p[0] - pr.a[0]) + pr.n[1] * (p[1] - pr.a[1]) > 0.0;
            let nf = if left { pr.n } else { [-pr.n[0], -pr.n[1]] };
            let shade = match pr.look {
                Look::Window => 1.0,
                _ => {
                    let q = [p[0] + t * d[0], p[1] + t * d[1]];
                    orient(nf) * falloff(t * d_len) * light_pool(q)
                }
            };
            let seed = match pr.look {
                Look::Wall | Look::Plain if !left => pr.seed ^ SIDE_SALT,
                _ => pr.seed,
            };
            let u = s * pr.len;
            let col = match pr.look {
                Look::Wall => WallCol::wall(seed, u),
                Look::Plain => WallCol::plain(seed, u),
                _ => WallCol::default(),
            };
            hits.push(Hit {
                t,
                u,
                shade,
                seed,
                src: i as u32,
                back: pr.box_id != 0 && left,
                t_front: f64::NAN,
                cos_v: 0.0,
                col,
            });
        }
        for (i, person) in self.people.iter().enumerate() {
            let c = [person.x_m, person.y_m];
            if let Some(t) = ray_cylinder(p, d, c, person.radius_m) {
                let q = [p[0] + t * d[0] - c[0], p[1] + t * d[1] - c[1]];
                let r = person.radius_m.max(1e-9);
                let cos_v = -(q[0] * d[0] + q[1] * d[1]) / (r * d_len);
                hits.push(Hit {
                    t,
                    u: 0.0,
                    shade: falloff(t * d_len) * light_pool([c[0] + q[0], c[1] + q[1]]),
                    seed: 0,
                    src: PERSON_FLAG | i as u32,
                    back: false,
                    t_front: f64::NAN,
                    cos_v: cos_v.clamp(0.0, 1.0) as f32,
                    col: WallCol::default(),
                });
            }
        }
        hits.sort_unstable_by(|a, b| a.t.total_cmp(&b.t));
        // Nothing behind the first full-height wall is visible.
        if let Some(k) = hits
            .iter()
            .position(|h| h.src & PERSON_FLAG == 0 && self.prims[h.src as usize].blocks)
        {
            hits.truncate(k + 1);
        }
        // Link each back face of a box to the face where the ray entered that box.
        for k in 0..hits.len() {
            if !hits[k].back {
                continue;
            }
            let id = self.prims[hits[k].src as usize].box_id;
            let front = hits[..k].iter().rev().find(|h| {
                h.src & PERSON_FLAG == 0 && !h.back && self.prims[h.src as usize].box_id == id
            });
            if let Some(f) = front {
                hits[k].t_front = f.t;
            }
        }
    }

    /// The grey level (before gain) seen along the column ray d at elevation slope `m`
    /// (tan of the elevation angle).
    fn sample(&self, hits: &[Hit], d: [f64; 2], d_len: f64, row: &SubRow) -> f32 {
        let h = self.cam_h;
        let m = row.m;
        for hit in hits {
            let z = h + hit.t * m;
            if z < 0.0 || z > self.ceiling {
                break;
            }
            if hit.src & PERSON_FLAG != 0 {
                let person = &self.people[(hit.src & !PERSON_FLAG) as usize];
                if z > person.height_m {
                    continue;
                }
                return person_tex(person, z, hit.cos_v)
                    * hit.shade
                    * (0.93 + 0.07 * (z / self.ceiling) as f32);
            }
            let pr = &self.prims[hit.src as usize];
            if hit.back && m < 0.0 && h > pr.top && hit.t_front.is_finite() && z <= pr.top {
                let z_front = h + hit.t_front * m;
                if z_front > pr.top {
                    // The ray came down through the box's top.
                    let t_top = (pr.top - h) / m;
                    let q = [self.cam[0] + t_top * d[0], self.cam[1] + t_top * d[1]];
                    return top_tex(pr.seed, q) * 0.97 * falloff(t_top * d_len);
                }
            }
            if z < pr.bottom || z > pr.top {
                continue;
            }
            let v = surface_tex(pr, hit, z);
            if v < 0.0 {
                continue; // transparent (knee space, between chair legs)
            }
            let lift = if pr.look == Look::Window {
                1.0
            } else {
                0.93 + 0.07 * (z / self.ceiling) as f32
            };
            return v * hit.shade * lift;
        }
        let t = row.t_floor_ceiling;
        if m < 0.0 {
            let q = [self.cam[0] + t * d[0], self.cam[1] + t * d[1]];
            floor_tex(q) * falloff(t * d_len) * light_pool(q)
        } else if m > 0.0 {
            let q = [self.cam[0] + t * d[0], self.cam[1] + t * d[1]];
            let (v, emissive) = ceiling_tex(q);
            if emissive {
                v
            } else {
                v * falloff(t * d_len)
            }
        } else {
            100.0
        }
    }
}

/// Render grey levels (row-major, 0..=255) of `view` through `cam`, each pixel the mean of
/// `supersample` × `supersample` rays. Deterministic.
pub fn render(
    plan: &FloorPlan,
    state: &SceneState,
    view: &View,
    cam: &Intrinsics,
    supersample: usize,
) -> Vec<u8> {
    let (w, h) = (cam.w, cam.h);
    let mut out = vec![0u8; w * h];
    if w == 0 || h == 0 {
        return out;
    }
    let ss = supersample.max(1);
    let prims: Vec<Prim> = scene_surfaces(plan, state)
        .iter()
        .map(|s| Prim::new(s, plan.ceiling_m))
        .collect();
    let ctx = Ctx {
        prims: &prims,
        people: &state.people,
        cam: [view.x_m, view.y_m],
        cam_h: view.height_m,
        ceiling: plan.ceiling_m,
    };
    let half_fov = 0.5 * cam.hfov_deg.to_radians();
    let f = 0.5 * w as f64 / half_fov.tan();
    let (cx, cy) = (0.5 * w as f64, 0.5 * h as f64);
    let fwd = [view.yaw_rad.cos(), view.yaw_rad.sin()];
    let right = [fwd[1], -fwd[0]];
    let inv = 1.0 / ss as f64;
    // Elevation slopes of the sub-rows, top to bottom.
    let (cam_h, ceiling) = (view.height_m, plan.ceiling_m);
    let slopes: Vec<SubRow> = (0..h * ss)
        .map(|r| {
            let m = (cy - (r as f64 + 0.5) * inv) / f;
            let t_floor_ceiling = if m < 0.0 {
                cam_h / -m
            } else if m > 0.0 {
                (ceiling - cam_h) / m
            } else {
                f64::INFINITY
            };
            SubRow { m, t_floor_ceiling }
        })
        .collect();
    let mut acc = vec![0f32; h];
    let mut hits: Vec<Hit> = Vec::with_capacity(prims.len() + state.people.len());
    let norm = (state.gain / (ss * ss) as f64) as f32;
    for col in 0..w {
        acc.iter_mut().for_each(|a| *a = 0.0);
        for sc in 0..ss {
            let x = ((col * ss + sc) as f64 + 0.5) * inv;
            let xi = (x - cx) / f;
            let d = [fwd[0] + xi * right[0], fwd[1] + xi * right[1]];
            let d_len = (d[0] * d[0] + d[1] * d[1]).sqrt();
            ctx.cast(d, d_len, &mut hits);
            for (a, rows) in acc.iter_mut().zip(slopes.chunks_exact(ss)) {
                for row in rows {
                    *a += ctx.sample(&hits, d, d_len, row);
                }
            }
        }
        for (row, a) in acc.iter().enumerate() {
            out[row * w + col] = ((a * norm).clamp(0.0, 255.0) + 0.5) as u8;
        }
    }
    out
}

// ------------------------------------------------------------------------------------------
// Textures: grey levels 0..255 as functions of (seed, position along the surface in m,
// height in m); a negative value means transparent.

fn surface_tex(pr: &Prim, hit: &Hit, z: f64) -> f32 {
    let (seed, u) = (hit.seed, hit.u);
    let v = match pr.look {
        Look::Wall => hit.col.wall_tex(seed, u, z),
        Look::Plain => hit.col.plain_tex(seed, u, z),
        Look::Door => door_tex(seed, u, z, pr.len, pr.top),
        Look::Window => window_tex(seed, u, z, pr.len, pr.bottom, pr.top),
        Look::Furniture => furniture_tex(seed, u, z, pr.len, pr.bottom, pr.top, hit.back),
    };
    v as f32
}

/// The column-constant part of a wall's texture at position `u` along it (computed once
/// per ray hit): paint, the poster and the small thing (switch, socket, picture) there.
#[derive(Debug, Clone, Copy, Default)]
struct WallCol {
    base: f64,
    skirt: f64,
    /// Poster (p_h == 0: none): hash, u inside it, width, bottom, height.
    p_hash: u64,
    p_u: f64,
    p_w: f64,
    p_z0: f64,
    p_h: f64,
    /// Small thing: 0 none, 1 switch, 2 picture, 3 socket, 4 corridor sign.
    s_kind: u8,
    s_hash: u64,
    s_u: f64,
    s_w: f64,
    s_z0: f64,
    s_h: f64,
}

impl WallCol {
    fn wall(seed: u64, u: f64) -> WallCol {
        let mut c = WallCol {
            base: 150.0 + 30.0 * u16f(mix(seed), 0),
            skirt: 92.0 + 10.0 * noise1(seed ^ 7, u * 2.0),
            ..WallCol::default()
        };
        // Posters, pictures and notice boards: at most one per 1.35 m cell.
        let cw = 1.35;
        let cell = ffloor(u / cw);
        let hc = h1(seed, cell as i64);
        if u16f(hc, 0) < 0.75 {
            let pw = 0.3 + 0.65 * u16f(hc, 1);
            let ph = 0.3 + 0.7 * u16f(hc, 2);
            let px0 = cell * cw + 0.05 + (cw - pw - 0.1) * u16f(hc, 3);
            let hc2 = mix(hc);
            let pu = u - px0;
            if pu >= 0.0 && pu < pw {
                c.p_hash = hc2;
                c.p_u = pu;
                c.p_w = pw;
                c.p_z0 = 0.95 + (2.25 - 0.95 - ph).max(0.0) * u16f(hc2, 0);
                c.p_h = ph;
            }
        }
        // Small things in an offset 0.95 m cell.
        let c2 = ffloor((u + 0.4) / 0.95);
        let hs = h1(seed ^ 0x5111, c2 as i64);
        let pick = u16f(hs, 0);
        let su = (u + 0.4) - c2 * 0.95;
        let (kind, s0, w, z0, h) = if pick < 0.3 {
            (1, 0.1 + 0.7 * u16f(hs, 1), 0.085, 1.05, 0.085)
        } else if pick < 0.5 {
            let pw = 0.18 + 0.15 * u16f(hs, 2);
            (
                2,
                0.1 + 0.5 * u16f(hs, 1),
                pw,
                1.6 + 0.2 * u16f(hs, 3),
                pw * 1.2,
            )
        } else if pick < 0.6 {
            (3, 0.1 + 0.7 * u16f(hs, 1), 0.08, 0.3, 0.08)
        } else {
            (0, 0.0, 0.0, 0.0, 0.0)
        };
        let pu = su - s0;
        if kind != 0 && pu >= 0.0 && pu < w {
            c.s_kind = kind;
            c.s_hash = mix(hs);
            c.s_u = pu;
            c.s_w = w;
            c.s_z0 = z0;
            c.s_h = h;
        }
        c
    }

    fn plain(seed: u64, u: f64) -> WallCol {
        let mut c = WallCol {
            base: 166.0 + 8.0 * u16f(mix(seed), 0),
            skirt: 118.0,
            ..WallCol::default()
        };
        // A rare small sign at eye height (cell of 4.5 m).
        let cell = ffloor(u / 4.5);
        let hc = h1(seed, cell as i64);
        if u16f(hc, 0) < 0.35 {
            let pu = u - (cell * 4.5 + 0.5 + 3.5 * u16f(hc, 1));
            if (0.0..0.3).contains(&pu) {
                c.s_kind = 4;
                c.s_hash = hc;
                c.s_u = pu;
                c.s_w = 0.3;
                c.s_z0 = 1.7;
                c.s_h = 0.12;
            }
        }
        c
    }

    fn wall_tex(&self, seed: u64, u: f64, z: f64) -> f64 {
        if z < 0.1 {
            return self.skirt;
        }
        if z < 0.115 {
            return 70.0;
        }
        if self.p_h > 0.0 {
            let pz = z - self.p_z0;
            if pz >= 0.0 && pz < self.p_h {
                return poster_tex(self.p_hash, self.p_u, pz, self.p_w, self.p_h);
            }
        }
        if let Some(v) = self.small(z) {
            return v;
        }
        self.base + 8.0 * (noise2(seed, u * 3.0, z * 3.0) - 0.5)
    }

    fn plain_tex(&self, seed: u64, u: f64, z: f64) -> f64 {
        if z < 0.08 {
            return self.skirt;
        }
        if let Some(v) = self.small(z) {
            return v;
        }
        self.base + 5.0 * (noise2(seed, u * 1.5, z * 1.5) - 0.5)
    }

    #[inline]
    fn small(&self, z: f64) -> Option<f64> {
        if self.s_kind == 0 {
            return None;
        }
        let pz = z - self.s_z0;
        if pz < 0.0 || pz >= self.s_h {
            return None;
        }
        let pu = self.s_u;
        Some(match self.s_kind {
            1 => {
                let edge = !(0.008..=0.077).contains(&pu) || !(0.008..=0.077).contains(&pz);
                if edge {
                    120.0
                } else {
                    228.0
                }
            }
            2 => poster_tex(self.s_hash, pu, pz, self.s_w, self.s_h),
            3 => {
                if (pu - 0.04).abs() < 0.012 {
                    90.0
                } else {
                    215.0
                }
            }
            _ => {
                if u16f(self.s_hash, 2) < 0.5 {
                    60.0
                } else {
                    225.0
                }
            }
        })
    }
}

fn poster_tex(h: u64, pu: f64, pz: f64, pw: f64, ph: f64) -> f64 {
    let frame = 0.015 + 0.02 * u16f(h, 0);
    if pu < frame || pz < frame || pu > pw - frame || pz > ph - frame {
        return if u16f(h, 1) < 0.5 { 35.0 } else { 200.0 };
    }
    let (iu, iz) = (pu - frame, pz - frame);
    let (iw, ih) = (pw - 2.0 * frame, ph - 2.0 * frame);
    let h2v = mix(h ^ 0xABCD);
    match (h >> 40) % 5 {
        0 => {
            // Blocks of colour.
            let nx = 2 + (h2v % 3) as i64;
            let ny = 2 + ((h2v >> 8) % 3) as i64;
            let i = ffloor((iu / iw) * nx as f64) as i64;
            let j = ffloor((iz / ih) * ny as f64) as i64;
            30.0 + 200.0 * u16f(h2(h2v, i, j), 1)
        }
        1 => {
            // A printed page: a dark title band, then lines of text.
            if iz > ih - 0.08 {
                return if iu < iw * (0.4 + 0.5 * u16f(h2v, 0)) {
                    45.0
                } else {
                    230.0
                };
            }
            let line = ffloor(iz / 0.035);
            let frac = iz / 0.035 - line;
            let ll = u16f(h1(h2v, line as i64), 0);
            if frac < 0.45 && iu > 0.02 && iu < 0.02 + (iw - 0.04) * (0.3 + 0.7 * ll) {
                70.0
            } else {
                232.0
            }
        }
        2 => {
            // A photograph.
            let a = noise2(h2v, iu * 9.0, iz * 9.0);
            let b = noise2(h2v ^ 1, iu * 25.0, iz * 25.0);
            25.0 + 170.0 * a + 50.0 * b
        }
        3 => {
            // Bold diagonal stripes.
            let k = 0.5 + 1.5 * u16f(h2v, 0);
            let s = ffloor((iu + iz * k) / (0.05 + 0.1 * u16f(h2v, 1))) as i64;
            if s & 1 == 0 {
                50.0
            } else {
                205.0
            }
        }
        _ => {
            // A cork board with pinned papers.
            let c = 0.16;
            let (i, j) = (ffloor(iu / c), ffloor(iz / c));
            let hp = h2(h2v, i as i64, j as i64);
            let (cu, cz) = (iu - i * c, iz - j * c);
            if u16f(hp, 0) < 0.5
                && cu > 0.02
                && cu < 0.02 + 0.12 * (0.6 + 0.4 * u16f(hp, 1))
                && cz > 0.015
                && cz < 0.14
            {
                215.0 + 25.0 * u16f(hp, 2)
            } else {
                105.0 + 30.0 * noise2(h2v, iu * 40.0, iz * 40.0)
            }
        }
    }
}

fn door_tex(seed: u64, u: f64, z: f64, len: f64, top: f64) -> f64 {
    let hs = mix(seed);
    let base = 115.0 + 70.0 * u16f(hs, 0);
    let dark = base * 0.65;
    // Handle and its plate near the free end.
    let hu = len - 0.1;
    if (u - hu).abs() < 0.025 && (0.9..1.15).contains(&z) {
        if (u - hu).abs() < 0.012 && (0.985..1.015).contains(&z) {
            return 25.0;
        }
        return 205.0;
    }
    if (u - (len - 0.04)).abs() < 0.05 && (0.97..1.03).contains(&z) {
        return 30.0; // the lever
    }
    if u < 0.045 || u > len - 0.045 || z > top - 0.045 {
        return dark;
    }
    if z < 0.15 {
        return 160.0; // kick plate
    }
    let grain = || 6.0 * (noise2(seed, u * 12.0, z * 1.5) - 0.5);
    // Two recessed panels.
    for (lo, hi) in [(0.25, 0.95), (1.12, top - 0.18)] {
        let (u0, u1) = (0.14, len - 0.14);
        if u >= u0 && u <= u1 && z >= lo && z <= hi {
            let e = 0.015;
            if z > hi - e || u < u0 + e {
                return base + 25.0;
            }
            if z < lo + e || u > u1 - e {
                return base - 35.0;
            }
            return base - 10.0 + grain();
        }
    }
    base + grain()
}

fn window_tex(seed: u64, u: f64, z: f64, len: f64, bottom: f64, top: f64) -> f64 {
    let frame = 85.0;
    let f = 0.06;
    if u < f || u > len - f || z < bottom + f || z > top - f {
        return frame;
    }
    let panes = ffloor(len / 0.75 + 0.5).max(1.0);
    let pw = len / panes;
    let pu = u - ffloor(u / pw) * pw;
    if pu < 0.022 || pu > pw - 0.022 {
        return frame;
    }
    let tz = top - 0.45;
    if (z - tz).abs() < 0.025 {
        return frame;
    }
    // Outside: bright sky above (brighter upwards), trees and buildings below, washed out.
    let horizon = 1.45 + 0.25 * noise1(seed, u * 1.3);
    if z > horizon {
        (232.0 + 20.0 * (z - horizon)).min(252.0)
    } else {
        145.0 + 95.0 * noise2(seed ^ 5, u * 6.0, z * 6.0)
    }
}

fn furniture_tex(seed: u64, u: f64, z: f64, len: f64, bottom: f64, top: f64, back: bool) -> f64 {
    let kind = seed & KIND_MASK;
    let face_seed = seed >> BOX_SHIFT;
    let long = len > 0.7;
    let grain = || noise2(face_seed, u * 8.0, z * 1.2) - 0.5;
    match kind {
        K_DESK => {
            if !long {
                if z > top - 0.03 {
                    return 95.0;
                }
                return 140.0 + 14.0 * grain();
            }
            if z > 0.665 {
                return 150.0 + 12.0 * grain();
            }
            if z > 0.65 {
                return 75.0;
            }
            if u < 0.05 || u > len - 0.05 {
                return 68.0; // legs
            }
            if !back && u > len - 0.46 && u < len - 0.05 {
                // Drawer pedestal.
                if z < 0.05 {
                    return 60.0;
                }
                let dz = (z - 0.05) / 0.2;
                let k = ffloor(dz);
                let fz = (dz - k) * 0.2;
                if fz < 0.01 {
                    return 70.0;
                }
                let cu = len - 0.255;
                if (u - cu).abs() < 0.06 && (fz - 0.1).abs() < 0.012 {
                    return 40.0;
                }
                return 148.0 + 10.0 * grain();
            }
            -1.0
        }
        K_MONITOR => {
            let e = 0.025;
            if u < e || u > len - e || z < bottom + e || z > top - e {
                return 30.0;
            }
            let vent = if ffloor((z - bottom) / 0.02) as i64 % 2 == 0 && z > top - 0.12 {
                -10.0
            } else {
                0.0
            };
            55.0 + 12.0 * noise2(face_seed, u * 6.0, z * 6.0) + vent
        }
        K_CUPBOARD => {
            if z < 0.08 {
                return 70.0;
            }
            if z > top - 0.04 {
                return 125.0;
            }
            if !long {
                return 168.0 + 8.0 * grain();
            }
            if u < 0.015 || u > len - 0.015 {
                return 110.0;
            }
            let mid = 0.5 * len;
            if (u - mid).abs() < 0.006 || (z - 0.95).abs() < 0.006 {
                return 60.0;
            }
            let du = (u - mid).abs();
            if (0.03..0.045).contains(&du) && (1.0..1.22).contains(&z) {
                return 45.0;
            }
            if (0.03..0.045).contains(&du) && (0.7..0.88).contains(&z) {
                return 45.0;
            }
            178.0 + 6.0 * grain()
        }
        K_RADIATOR => {
            if z < bottom + 0.03 || z > top - 0.03 {
                return 195.0;
            }
            let r = u / 0.05;
            if r - ffloor(r) < 0.35 {
                150.0
            } else {
                215.0
            }
        }
        K_SEAT => {
            if z > SEAT_TOP_M - 0.06 {
                return 70.0 + 10.0 * grain();
            }
            if u < 0.035 || u > len - 0.035 {
                return 40.0;
            }
            -1.0
        }
        K_BACKREST => 60.0 + 10.0 * grain(),
        K_BOARD => board_tex(face_seed, u, z, len, bottom, top),
        _ => shelf_tex(face_seed, u, z, len, top, long),
    }
}

fn board_tex(seed: u64, u: f64, z: f64, len: f64, bottom: f64, top: f64) -> f64 {
    let f = 0.025;
    if len < 0.1 || u < f || u > len - f || z < bottom + f || z > top - f {
        return 190.0; // aluminium frame
    }
    let (iu, iz) = (u - f, z - bottom - f);
    let c = 0.19;
    let (i, j) = (ffloor(iu / c), ffloor(iz / c));
    let hp = h2(seed, i as i64, j as i64);
    let (cu, cz) = (iu - i * c, iz - j * c);
    let pw = 0.1 + 0.07 * u16f(hp, 1);
    let ph = 0.1 + 0.07 * u16f(hp, 2);
    let (du, dz) = (
        0.01 + 0.06 * u16f(hp, 3),
        0.01 + (c - ph - 0.01).max(0.0) * 0.5,
    );
    if u16f(hp, 0) < 0.6 && cu > du && cu < du + pw && cz > dz && cz < dz + ph {
        let line = ffloor((cz - dz) / 0.012);
        if (cz - dz) / 0.012 - line < 0.4
            && cz < dz + ph - 0.03
            && cu > du + 0.01
            && cu < du + pw - 0.01
        {
            return 150.0;
        }
        return 230.0;
    }
    100.0 + 35.0 * noise2(seed, iu * 30.0, iz * 30.0)
}

fn shelf_tex(seed: u64, u: f64, z: f64, len: f64, top: f64, long: bool) -> f64 {
    if z < 0.08 {
        return 80.0;
    }
    if z > top - 0.03 {
        return 150.0;
    }
    if !long {
        return 140.0 + 8.0 * (noise2(seed, u * 8.0, z * 1.2) - 0.5);
    }
    if u < 0.025 || u > len - 0.025 {
        return 95.0;
    }
    let pitch = 0.36;
    let zr = (z - 0.08) / pitch;
    let row = ffloor(zr);
    let fz = (zr - row) * pitch;
    if fz < 0.022 {
        return 150.0;
    }
    // Books: widths 2–5 cm (a warped index), heights 60–95 % of the gap, some gaps.
    let rs = h1(seed, row as i64);
    let w = u * 28.0 + 9.0 * noise1(rs, u * 3.0);
    let bi = ffloor(w);
    let hb = h1(rs, bi as i64);
    if u16f(hb, 0) < 0.1 {
        return 42.0;
    }
    let book_top = 0.022 + (pitch - 0.04) * (0.6 + 0.35 * u16f(hb, 1));
    if fz > book_top {
        return 42.0;
    }
    if w - bi < 0.08 {
        return 28.0;
    }
    let g = 40.0 + 185.0 * u16f(hb, 2);
    let band = u16f(hb, 3);
    if band < 0.5 && (fz - book_top + 0.06).abs() < 0.012 {
        return if g > 130.0 { g - 80.0 } else { g + 80.0 };
    }
    g
}

fn person_tex(p: &Person, z: f64, cos_v: f32) -> f32 {
    let lit = 0.55 + 0.45 * cos_v;
    let g = if z > p.height_m - 0.24 {
        if z > p.height_m - 0.06 {
            45.0 // hair
        } else {
            165.0 // face
        }
    } else if z < 0.85 * p.height_m / 1.75 {
        p.shade * 0.7
    } else {
        p.shade
    };
    g * lit
}

fn top_tex(seed: u64, q: [f64; 2]) -> f32 {
    let kind = seed & KIND_MASK;
    let id = seed >> BOX_SHIFT;
    let v = match kind {
        K_DESK => {
            // Light desk top with papers and a keyboard-sized dark patch.
            let c = 0.4;
            let (i, j) = (ffloor(q[0] / c), ffloor(q[1] / c));
            let hp = h2(id, i as i64, j as i64);
            let (cu, cv) = (q[0] - i * c, q[1] - j * c);
            if u16f(hp, 0) < 0.3 && cu > 0.05 && cu < 0.3 && cv > 0.05 && cv < 0.35 {
                238.0
            } else if u16f(hp, 0) > 0.9 && cu > 0.02 && cu < 0.38 && cv > 0.12 && cv < 0.26 {
                50.0
            } else {
                172.0 + 14.0 * (noise2(id, q[0] * 4.0, q[1] * 4.0) - 0.5)
            }
        }
        K_SEAT => 80.0 + 10.0 * (noise2(id, q[0] * 10.0, q[1] * 10.0) - 0.5),
        K_BACKREST => 55.0,
        K_BOARD => 190.0,
        K_RADIATOR => 185.0,
        K_MONITOR => 40.0,
        _ => 140.0,
    };
    v as f32
}

fn floor_tex(q: [f64; 2]) -> f32 {
    let (x, y) = (q[0], q[1]);
    let v = if (0.0..=6.0).contains(&x) && (0.0..=6.0).contains(&y) {
        // Lab carpet.
        let (i, j) = (ffloor(x * 16.0) as i64, ffloor(y * 16.0) as i64);
        95.0 + 16.0 * (noise2(0xCA4E, x * 2.5, y * 2.5) - 0.5)
            + 7.0
                * (fin(0xCA4F
                    ^ (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
                    ^ (j as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F))
                    - 0.5)
    } else if (6.3..7.7).contains(&x) && (2.65..3.35).contains(&y) {
        // Doormat in the entry.
        if ffloor((x - 6.3) / 0.04) as i64 % 2 == 0 {
            48.0
        } else {
            62.0
        }
    } else {
        // Tiles, 0.5 m, low contrast.
        let t = 0.5;
        let (i, j) = (ffloor(x / t), ffloor(y / t));
        let (fu, fv) = (x - i * t, y - j * t);
        if fu < 0.012 || fv < 0.012 {
            120.0
        } else {
            134.0 + 8.0 * u16f(h2(0x711E, i as i64, j as i64), 0)
        }
    };
    v as f32
}

/// The ceiling's grey at q and whether it is a light (emissive, no falloff). Light panels
/// (0.6 × 1.2 m) centred on the odd metres; a 0.6 m tile grid.
fn ceiling_tex(q: [f64; 2]) -> (f32, bool) {
    let (x, y) = (q[0], q[1]);
    let lx = x - (2.0 * ffloor((x - 1.0) / 2.0 + 0.5) + 1.0);
    let ly = y - (2.0 * ffloor((y - 1.0) / 2.0 + 0.5) + 1.0);
    if lx.abs() < 0.3 && ly.abs() < 0.6 {
        if lx.abs() > 0.27 || ly.abs() > 0.57 {
            return (150.0, false);
        }
        return (252.0, true);
    }
    let g = 0.6;
    let (fu, fv) = (x / g - ffloor(x / g), y / g - ffloor(y / g));
    if fu < 0.02 || fv < 0.02 {
        (180.0, false)
    } else {
        (205.0, false)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const NODE_H_M: f64 = 1.0;

    fn cam72() -> Intrinsics {
        Intrinsics {
            w: 72,
            h: 58,
            hfov_deg: 60.0,
        }
    }

    fn cam320() -> Intrinsics {
        Intrinsics {
            w: 320,
            h: 240,
            hfov_deg: 60.0,
        }
    }

    fn at(plan: &FloorPlan, id: &str, yaw_deg: f64) -> View {
        let n = plan.node(id).unwrap();
        View {
            x_m: n.x_m,
            y_m: n.y_m,
            yaw_rad: yaw_deg.to_radians(),
            height_m: NODE_H_M,
        }
    }

    fn mean(img: &[u8]) -> f64 {
        img.iter().map(|&v| v as f64).sum::<f64>() / img.len() as f64
    }

    fn sd(img: &[u8]) -> f64 {
        let m = mean(img);
        (img.iter().map(|&v| (v as f64 - m).powi(2)).sum::<f64>() / img.len() as f64).sqrt()
    }

    fn grad_x(img: &[u8], w: usize) -> f64 {
        let mut s = 0.0;
        let mut n = 0;
        for row in img.chunks_exact(w) {
            for p in row.windows(2) {
                s += (p[1] as f64 - p[0] as f64).abs();
                n += 1;
            }
        }
        s / n as f64
    }

    #[test]
    fn the_plan_has_its_nodes_doors_and_clearances() {
        for seed in [0, 1, 7, 12345] {
            let plan = bellotto_lab(seed);
            assert_eq!(plan.nodes.len(), 15);
            assert_eq!(plan.doors.len(), 2);
            assert!(plan.chairs.len() >= 3);
            assert_eq!(plan.doors[0].id, "lab_entry");
            assert!(plan.doors[0].a[0] == 6.0 && plan.doors[1].a[0] == 8.0);
            let n9 = plan.node("9").unwrap();
            assert_eq!((n9.x_m, n9.y_m, n9.area), (5.0, 3.0, "lab"));
            assert_eq!(plan.node("10").unwrap().area, "entry");
            assert_eq!(plan.node("15").unwrap().y_m, -2.5);
            // Every node at least 0.6 m from every furniture face (chairs included).
            let mut furn: Vec<Surface> = plan
                .surfaces
                .iter()
                .filter(|s| s.look == Look::Furniture)
                .cloned()
                .collect();
            for ch in &plan.chairs {
                chair_surfaces(ch, 0.0, 0.0, &mut furn);
            }
            for n in &plan.nodes {
                for s in &furn {
                    let d = dist_to_segment([n.x_m, n.y_m], s.a, s.b);
                    assert!(d >= 0.6, "seed {seed} node {} at {d:.2} m from {s:?}", n.id);
                }
            }
        }
    }

    fn dist_to_segment(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
        let e = [b[0] - a[0], b[1] - a[1]];
        let l2 = e[0] * e[0] + e[1] * e[1];
        let t = (((p[0] - a[0]) * e[0] + (p[1] - a[1]) * e[1]) / l2).clamp(0.0, 1.0);
        let q = [a[0] + t * e[0] - p[0], a[1] + t * e[1] - p[1]];
        (q[0] * q[0] + q[1] * q[1]).sqrt()
    }

    #[test]
    fn renders_are_deterministic_and_seed_dependent() {
        let plan = bellotto_lab(3);
        let st = SceneState::closed(&plan);
        let v = at(&plan, "1", 30.0);
        let a = render(&plan, &st, &v, &cam72(), 3);
        let b = render(&bellotto_lab(3), &st, &v, &cam72(), 3);
        assert_eq!(a, b);
        assert_eq!(a.len(), 72 * 58);
        let c = render(&bellotto_lab(4), &st, &v, &cam72(), 3);
        assert_ne!(a, c);
    }

    #[test]
    fn lab_views_have_contrast_and_the_corridor_less_structure() {
        let plan = bellotto_lab(0);
        let st = SceneState::closed(&plan);
        let mut lab_grad = Vec::new();
        for (id, yaw) in [
            ("1", 0.0),
            ("1", -90.0),
            ("5", 90.0),
            ("8", 180.0),
            ("3", 45.0),
        ] {
            let img = render(&plan, &st, &at(&plan, id, yaw), &cam72(), 3);
            assert!(sd(&img) > 20.0, "node {id} yaw {yaw}: sd {}", sd(&img));
            lab_grad.push(grad_x(&img, 72));
        }
        for yaw in [90.0, -90.0, 0.0] {
            let img = render(&plan, &st, &at(&plan, "12", yaw), &cam72(), 3);
            let g = grad_x(&img, 72);
            let lab_min = lab_grad.iter().cloned().fold(f64::INFINITY, f64::min);
            assert!(
                g < lab_min,
                "corridor yaw {yaw}: {g:.2} vs lab {lab_grad:?}"
            );
        }
    }

    #[test]
    fn views_differ_between_places_and_directions() {
        let plan = bellotto_lab(0);
        let st = SceneState::closed(&plan);
        let imgs: Vec<Vec<u8>> = [
            ("1", 0.0),
            ("1", 90.0),
            ("2", 0.0),
            ("6", 0.0),
            ("6", 180.0),
        ]
        .iter()
        .map(|(id, yaw)| render(&plan, &st, &at(&plan, id, *yaw), &cam72(), 2))
        .collect();
        for i in 0..imgs.len() {
            for j in i + 1..imgs.len() {
                let d = imgs[i]
                    .iter()
                    .zip(&imgs[j])
                    .map(|(&a, &b)| (a as f64 - b as f64).abs())
                    .sum::<f64>()
                    / imgs[i].len() as f64;
                assert!(d > 10.0, "views {i} and {j} differ by only {d:.1}");
            }
        }
    }

    #[test]
    fn door_state_shows_from_node_9_and_not_from_node_1_facing_away() {
        let plan = bellotto_lab(0);
        let closed = SceneState::closed(&plan);
        let mut open = closed.clone();
        open.doors_open[0] = true;
        let share = |v: &View| {
            let a = render(&plan, &closed, v, &cam72(), 2);
            let b = render(&plan, &open, v, &cam72(), 2);
            a.iter()
                .zip(&b)
                .filter(|(x, y)| (**x as i32 - **y as i32).abs() > 8)
                .count() as f64
                / a.len() as f64
        };
        let facing = share(&at(&plan, "9", 0.0));
        assert!(facing > 0.2, "share changed facing the door {facing}");
        let away = share(&at(&plan, "1", 180.0));
        assert_eq!(away, 0.0);
    }

    #[test]
    fn a_person_in_front_changes_the_centre_columns() {
        let plan = bellotto_lab(0);
        let st = SceneState::closed(&plan);
        let v = at(&plan, "3", 90.0);
        let mut with = st.clone();
        with.people.push(Person {
            x_m: 4.0,
            y_m: 3.0,
            radius_m: 0.22,
            height_m: 1.75,
            shade: 40.0,
        });
        let cam = cam72();
        let a = render(&plan, &st, &v, &cam, 2);
        let b = render(&plan, &with, &v, &cam, 2);
        let col_mean = |img: &[u8], c: usize| {
            (0..cam.h).map(|r| img[r * cam.w + c] as f64).sum::<f64>() / cam.h as f64
        };
        for c in 33..39 {
            assert!(col_mean(&b, c) < col_mean(&a, c) - 20.0, "column {c}");
        }
        // Far from the person's columns nothing changes.
        assert_eq!(col_mean(&a, 2), col_mean(&b, 2));
        assert_eq!(
            depth_m(&plan, &with, 4.0, 2.0, std::f64::consts::FRAC_PI_2)
                .map(|d| (d * 100.0).round()),
            Some(78.0)
        );
    }

    #[test]
    fn gain_scales_the_mean() {
        let plan = bellotto_lab(0);
        let mut st = SceneState::closed(&plan);
        let v = at(&plan, "6", -60.0);
        let a = mean(&render(&plan, &st, &v, &cam72(), 3));
        st.gain = 0.5;
        let b = mean(&render(&plan, &st, &v, &cam72(), 3));
        assert!((b / a - 0.5).abs() < 0.05, "{a} -> {b}");
    }

    /// A wall at x = 0 and, 1 cm in front of it, a 0.6 m wide door-look panel: rendered
    /// with and without the panel, the changed columns at the horizon measure its width.
    fn panel_width_px(cam_x_m: f64, with_panel: bool) -> Vec<u8> {
        let mut surfaces = vec![Surface {
            a: [0.0, -5.0],
            b: [0.0, 5.0],
            bottom_m: 0.0,
            top_m: 2.6,
            look: Look::Plain,
            seed: 11,
        }];
        if with_panel {
            surfaces.push(Surface {
                a: [-0.01, 0.3],
                b: [-0.01, -0.3],
                bottom_m: 0.0,
                top_m: 2.0,
                look: Look::Door,
                seed: 5,
            });
        }
        let plan = FloorPlan {
            surfaces,
            doors: vec![],
            chairs: vec![],
            nodes: vec![],
            ceiling_m: 2.6,
        };
        let st = SceneState::closed(&plan);
        let v = View {
            x_m: cam_x_m,
            y_m: 0.0,
            yaw_rad: 0.0,
            height_m: 1.0,
        };
        render(&plan, &st, &v, &cam320(), 2)
    }

    #[test]
    fn moving_towards_a_wall_makes_its_features_wider_in_true_perspective() {
        let cam = cam320();
        let f = 0.5 * cam.w as f64 / (0.5 * cam.hfov_deg.to_radians()).tan();
        let mut widths = Vec::new();
        for x in [-2.0, -1.5] {
            let a = panel_width_px(x, false);
            let b = panel_width_px(x, true);
            let row = cam.h / 2 + 10; // z a bit below 1 m
            let changed: Vec<usize> = (0..cam.w)
                .filter(|&c| a[row * cam.w + c] != b[row * cam.w + c])
                .collect();
            let w_px = (changed.last().unwrap() - changed[0] + 1) as f64;
            let depth = -x - 0.01;
            let expect = f * 0.6 / depth;
            assert!(
                (w_px - expect).abs() <= 3.0,
                "x {x}: {w_px} px vs {expect:.1}"
            );
            widths.push(w_px);
        }
        assert!(widths[1] > widths[0] * 1.25, "{widths:?}");
    }

    #[test]
    fn depth_is_the_first_surface() {
        let plan = bellotto_lab(0);
        let closed = SceneState::closed(&plan);
        // Node 1 facing −y: the desk front at y = 0.8 if a desk covers x = 2, else the window
        // (y = 0.01) in front of the wall y = 0.
        let d = depth_m(&plan, &closed, 2.0, 2.0, -std::f64::consts::FRAC_PI_2).unwrap();
        let desk_covers = plan.surfaces.iter().any(|s| {
            s.look == Look::Furniture
                && s.seed & KIND_MASK == K_DESK
                && s.a[1] == 0.8
                && s.b[1] == 0.8
                && s.a[0].min(s.b[0]) <= 2.0
                && s.a[0].max(s.b[0]) >= 2.0
        });
        let expect = if desk_covers { 1.2 } else { 1.99 };
        assert!((d - expect).abs() < 1e-6, "{d} vs {expect}");
        // Node 9 facing the lab door: 1 m closed; open, through the entry to the next door.
        let n9 = plan.node("9").unwrap();
        assert!((depth_m(&plan, &closed, n9.x_m, n9.y_m, 0.0).unwrap() - 1.0).abs() < 1e-9);
        let mut open = closed.clone();
        open.doors_open[0] = true;
        assert!((depth_m(&plan, &open, n9.x_m, n9.y_m, 0.0).unwrap() - 3.0).abs() < 1e-9);
        // Nothing to hit.
        let empty = FloorPlan {
            surfaces: vec![],
            doors: vec![],
            chairs: vec![],
            nodes: vec![],
            ceiling_m: 2.6,
        };
        assert_eq!(
            depth_m(&empty, &SceneState::closed(&empty), 0.0, 0.0, 0.0),
            None
        );
    }

    #[test]
    fn moving_a_chair_changes_the_view_of_it() {
        let plan = bellotto_lab(0);
        let st = SceneState::closed(&plan);
        let mut moved = st.clone();
        moved.chair_moves = vec![[0.0, 0.0]; plan.chairs.len()];
        moved.chair_moves[0] = [0.3, 0.2];
        let v = at(&plan, "1", -110.0);
        let a = render(&plan, &st, &v, &cam72(), 2);
        let b = render(&plan, &moved, &v, &cam72(), 2);
        let changed = a.iter().zip(&b).filter(|(x, y)| x != y).count();
        assert!(changed > 100, "{changed}");
    }

    #[test]
    fn wall_segments_close_the_rooms() {
        let plan = bellotto_lab(0);
        let segs = wall_segments(&plan);
        assert!(segs.iter().any(|(id, _, _)| id == "lab_entry"));
        assert!(segs.iter().any(|(id, _, _)| id == "entry_corridor"));
        assert!(segs.iter().any(|(id, _, _)| id.starts_with("chair_0_")));
        // Rays from every node in 72 directions hit a segment within the plan's extent.
        for n in &plan.nodes {
            for k in 0..72 {
                let yaw = k as f64 * 5f64.to_radians();
                let d = [yaw.cos(), yaw.sin()];
                let hit = segs.iter().any(|(_, a, b)| {
                    let pr = Prim::new(
                        &Surface {
                            a: *a,
                            b: *b,
                            bottom_m: 0.0,
                            top_m: 1.0,
                            look: Look::Wall,
                            seed: 0,
                        },
                        2.6,
                    );
                    ray_segment([n.x_m, n.y_m], d, &pr).is_some_and(|(t, _)| t < 11.0)
                });
                assert!(hit, "node {} yaw {k}", n.id);
            }
        }
    }

    #[test]
    fn desk_tops_show_from_above() {
        // From node 1 looking at desk A, the lower image half holds the light desk top
        // (≈ 170) between the dark carpet and the window.
        let plan = bellotto_lab(0);
        let st = SceneState::closed(&plan);
        let img = render(&plan, &st, &at(&plan, "1", -120.0), &cam72(), 2);
        let bright_low = img[72 * 36..72 * 50].iter().filter(|&&v| v > 140).count();
        assert!(bright_low > 50, "{bright_low}");
    }
}
