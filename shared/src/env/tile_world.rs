//! TileWorld: a square room of coloured floor tiles (neutral, red, green) with grey walls, seen
//! first-person through a deterministic software ray caster.
//!
//! World coordinates: the floor is the rectangle `[0, cols] x [0, rows]` in `(x, z)`, tile
//! `(col, row)` covering `[col, col+1] x [row, row+1]`; `y` is up. A heading of `θ` degrees looks
//! along `(cos θ, sin θ)`; seen from above with `x` to the right and `z` downward, turning right
//! increases `θ` (clockwise). Observation: RGB `[3, R, R]` in `[0, 1]`. Actions 0 turn-left,
//! 1 turn-right, 2 forward.

use std::path::PathBuf;

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::maps::{MAX_MAP_SIDE, MapError, parse_grid, read_map_file};
use super::{BASE_MAP_EPISODE, EnvConfig, EnvError, Environment, Step};
use crate::field_error::ConfigError;
use crate::rng::{Purpose, stream};

/// Action: turn left by `turn_deg`.
pub const TURN_LEFT: usize = 0;
/// Action: turn right by `turn_deg`.
pub const TURN_RIGHT: usize = 1;
/// Action: move forward by `step_len`.
pub const FORWARD: usize = 2;
/// Number of actions.
pub const NUM_ACTIONS: usize = 3;
/// Number of tile categories.
pub const NUM_CATEGORIES: usize = 3;
/// Category names, indexed by category.
pub const CATEGORY_NAMES: [&str; NUM_CATEGORIES] = ["neutral", "red", "green"];

/// Base colour of a neutral floor tile (sand).
pub const NEUTRAL_RGB: [f32; 3] = [0.85, 0.75, 0.50];
/// Base colour of a red floor tile.
pub const RED_RGB: [f32; 3] = [0.85, 0.18, 0.18];
/// Base colour of a green floor tile.
pub const GREEN_RGB: [f32; 3] = [0.20, 0.72, 0.30];
/// Base colour of the walls (grey).
pub const WALL_RGB: [f32; 3] = [0.60, 0.60, 0.60];
/// Colour of the sky above the walls (unshaded).
pub const SKY_RGB: [f32; 3] = [0.45, 0.70, 0.95];
/// Smallest shading factor: every shaded pixel is `f * base` with `f` in `[SHADE_MIN, 1]`.
pub const SHADE_MIN: f32 = 0.35;
/// Shading factor of walls facing the z axis, relative to walls facing the x axis.
pub const Z_WALL_SHADE: f32 = 0.85;

/// One floor tile.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum Floor {
    /// `.`: neutral.
    #[default]
    Neutral,
    /// `R`: red.
    Red,
    /// `G`: green.
    Green,
}

impl Floor {
    /// Letters accepted in TileWorld maps.
    pub const ALLOWED: &'static str = ". (neutral), R (red), G (green)";

    /// The tile for a map letter.
    pub fn from_letter(c: char) -> Option<Self> {
        match c {
            '.' => Some(Self::Neutral),
            'R' => Some(Self::Red),
            'G' => Some(Self::Green),
            _ => None,
        }
    }

    /// The map letter.
    pub fn letter(self) -> char {
        match self {
            Self::Neutral => '.',
            Self::Red => 'R',
            Self::Green => 'G',
        }
    }

    /// Category: 0 neutral, 1 red, 2 green.
    pub fn category(self) -> usize {
        match self {
            Self::Neutral => 0,
            Self::Red => 1,
            Self::Green => 2,
        }
    }

    /// Unshaded colour.
    pub fn rgb(self) -> [f32; 3] {
        match self {
            Self::Neutral => NEUTRAL_RGB,
            Self::Red => RED_RGB,
            Self::Green => GREEN_RGB,
        }
    }
}

/// A rectangular floor: `cols` tiles along x, `rows` along z, row-major (`row * cols + col`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FloorMap {
    cols: usize,
    rows: usize,
    tiles: Vec<Floor>,
}

impl FloorMap {
    /// Parses rows of `.`, `R`, `G`; row `r` is z in `[r, r+1]`, column `c` is x in `[c, c+1]`.
    pub fn parse<S: AsRef<str>>(rows: &[S]) -> Result<Self, MapError> {
        let (rows, cols, tiles) = parse_grid(rows, Floor::ALLOWED, Floor::from_letter)?;
        Ok(Self { cols, rows, tiles })
    }

    /// Reads and parses a floor map file (one row per line, blank trailing lines ignored).
    pub fn from_file(path: &std::path::Path) -> Result<Self, MapError> {
        Self::parse(&read_map_file(path)?)
    }

    /// A random floor: each tile red with probability `red_prob`, else green with probability
    /// `green_prob`, else neutral (one uniform draw per tile: `u < red` red, `u < red + green`
    /// green).
    pub fn random(
        cols: usize,
        rows: usize,
        red_prob: f64,
        green_prob: f64,
        rng: &mut impl Rng,
    ) -> Self {
        let tiles = (0..cols * rows)
            .map(|_| {
                let u: f64 = rng.random();
                if u < red_prob {
                    Floor::Red
                } else if u < red_prob + green_prob {
                    Floor::Green
                } else {
                    Floor::Neutral
                }
            })
            .collect();
        Self { cols, rows, tiles }
    }

    /// Tiles along x.
    pub fn cols(&self) -> usize {
        self.cols
    }

    /// Tiles along z.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// All tiles, row-major.
    pub fn tiles(&self) -> &[Floor] {
        &self.tiles
    }

    /// The tile at (`col`, `row`), or `None` outside.
    pub fn get(&self, col: usize, row: usize) -> Option<Floor> {
        (col < self.cols && row < self.rows).then(|| self.tiles[row * self.cols + col])
    }

    /// `(col, row)` of the tile containing the floor point (`x`, `z`), clamped into the room.
    pub fn cell_of(&self, x: f32, z: f32) -> (usize, usize) {
        let col = (x.floor().max(0.0) as usize).min(self.cols.saturating_sub(1));
        let row = (z.floor().max(0.0) as usize).min(self.rows.saturating_sub(1));
        (col, row)
    }

    /// Distance from the floor point (`x`, `z`) to the nearest tile whose category differs
    /// from that of the tile containing it ([`FloorMap::at_point`]), in tiles; `None` when
    /// every tile has that category. Per tile `[c, c+1] x [r, r+1]`:
    /// `d = hypot(max(c - x, 0, x - c - 1), max(r - z, 0, z - r - 1))`, the minimum over the
    /// differing tiles. Near 0 the category turns on where exactly the agent stands.
    pub fn boundary_distance(&self, x: f32, z: f32) -> Option<f32> {
        let here = self.at_point(x, z).category();
        let gap = |p: f32, lo: f32| (lo - p).max(p - lo - 1.0).max(0.0);
        (0..self.rows)
            .flat_map(|r| (0..self.cols).map(move |c| (c, r)))
            .filter(|&(c, r)| self.tiles[r * self.cols + c].category() != here)
            .map(|(c, r)| gap(x, c as f32).hypot(gap(z, r as f32)))
            .reduce(f32::min)
    }

    /// The tile containing the floor point (`x`, `z`), clamped into the room.
    pub fn at_point(&self, x: f32, z: f32) -> Floor {
        let (col, row) = self.cell_of(x, z);
        self.tiles
            .get(row * self.cols + col)
            .copied()
            .unwrap_or_default()
    }

    /// The floor as row strings.
    pub fn to_rows(&self) -> Vec<String> {
        self.tiles
            .chunks(self.cols.max(1))
            .map(|r| r.iter().map(|t| t.letter()).collect())
            .collect()
    }
}

/// The agent's pose: position `(x, z)` in tile units and heading in degrees in `[0, 360)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    /// x position (columns).
    pub x: f32,
    /// z position (rows).
    pub z: f32,
    /// Heading in degrees; 0 looks along +x, 90 along +z.
    pub heading_deg: f32,
}

impl Pose {
    /// Unit view direction `(cos θ, sin θ)`.
    pub fn direction(&self) -> [f32; 2] {
        let (s, c) = self.heading_deg.to_radians().sin_cos();
        [c, s]
    }
}

/// Camera parameters of the first-person view.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct View {
    /// Image side R in pixels (the image is R x R).
    pub resolution: usize,
    /// Horizontal (and, the image being square, vertical) field of view in degrees.
    pub fov_deg: f32,
    /// Eye height above the floor in tile units.
    pub eye_height: f32,
    /// Wall height in tile units.
    pub wall_height: f32,
    /// Distance shading: factor `1 / (1 + fog * depth)`, floored at [`SHADE_MIN`].
    pub fog: f32,
}

/// Shading factor for a surface at `depth`: `clamp(base / (1 + fog * depth), SHADE_MIN, 1)`.
fn shade(base: f32, fog: f32, depth: f32) -> f32 {
    (base / (1.0 + fog * depth)).clamp(SHADE_MIN, 1.0)
}

/// What the ray of one pixel meets first.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Hit {
    /// The floor at depth `t_floor`, in tile `(col, row)` (clamped into the room).
    Floor {
        /// Column of the tile.
        col: usize,
        /// Row of the tile.
        row: usize,
        /// Depth along the view direction.
        depth: f32,
    },
    /// A wall, with its shading factor.
    Wall(f32),
    /// The sky above the walls.
    Sky,
}

/// Casts the ray of every pixel of the view of `floor` from `pose` and calls
/// `each(row, col, hit)` in column-major order (the ray geometry of [`render_view`]).
fn cast(floor: &FloorMap, pose: &Pose, view: &View, mut each: impl FnMut(usize, usize, Hit)) {
    let r = view.resolution;
    let half = r as f32 / 2.0;
    let tan_half = (view.fov_deg.to_radians() / 2.0).tan();
    let [fx, fz] = pose.direction();
    let (rx, rz) = (-fz, fx);
    let (w, d) = (floor.cols() as f32, floor.rows() as f32);
    for c in 0..r {
        let u = ((c as f32 + 0.5) / half - 1.0) * tan_half;
        let (dx, dz) = (fx + u * rx, fz + u * rz);
        let tx = if dx > 1e-9 {
            (w - pose.x) / dx
        } else if dx < -1e-9 {
            -pose.x / dx
        } else {
            f32::INFINITY
        };
        let tz = if dz > 1e-9 {
            (d - pose.z) / dz
        } else if dz < -1e-9 {
            -pose.z / dz
        } else {
            f32::INFINITY
        };
        let (t_wall, side) = if tx <= tz {
            (tx, 1.0)
        } else {
            (tz, Z_WALL_SHADE)
        };
        let t_wall = t_wall.max(0.0);
        let wall_shade = shade(side, view.fog, t_wall);
        for row in 0..r {
            let v = (half - row as f32 - 0.5) / half * tan_half;
            let height_at_wall = view.eye_height + v * t_wall;
            let hit = if v < 0.0 && height_at_wall < 0.0 {
                let depth = view.eye_height / -v;
                let (col, row) = floor.cell_of(pose.x + depth * dx, pose.z + depth * dz);
                Hit::Floor { col, row, depth }
            } else if height_at_wall <= view.wall_height {
                Hit::Wall(wall_shade)
            } else {
                Hit::Sky
            };
            each(row, c, hit);
        }
    }
}

/// Renders the first-person view of `floor` from `pose` into `out` (`[3, R, R]`, CHW, RGB in
/// `[0, 1]`); does nothing if `out.len() != 3 * R * R`.
///
/// One ray per column `c`: with `u = ((c + 0.5) / (R/2) - 1) * tan(fov/2)`, the ray is
/// `d = forward + u * right` (`right = (-sin θ, cos θ)`), so its parameter `t` is the depth along
/// `forward`. The room box gives the wall depth `t_w = min` over the axes of
/// `(wall - p) / d`. Pixel row `r` has vertical slope `v = (R/2 - r - 0.5) / (R/2) * tan(fov/2)`;
/// at depth `t` its ray is at height `eye + v t`. If `v < 0` and the floor depth
/// `t_f = eye / -v` is below `t_w`, the pixel shows the floor tile at `p + t_f d`; else if
/// `eye + v t_w <= wall_height` it shows the wall; else the sky.
pub fn render_view(floor: &FloorMap, pose: &Pose, view: &View, out: &mut [f32]) {
    let r = view.resolution;
    let plane = r * r;
    if out.len() != 3 * plane || r == 0 {
        return;
    }
    cast(floor, pose, view, |row, c, hit| {
        let rgb = match hit {
            Hit::Floor { col, row, depth } => {
                let tile = floor.get(col, row).unwrap_or_default();
                let f = shade(1.0, view.fog, depth);
                let base = tile.rgb();
                [base[0] * f, base[1] * f, base[2] * f]
            }
            Hit::Wall(f) => [WALL_RGB[0] * f, WALL_RGB[1] * f, WALL_RGB[2] * f],
            Hit::Sky => SKY_RGB,
        };
        let i = row * r + c;
        out[i] = rgb[0];
        out[plane + i] = rgb[1];
        out[2 * plane + i] = rgb[2];
    });
}

/// Marks in `seen` (row-major, `cols * rows` entries) every floor tile that at least one pixel
/// of the view from `pose` shows; does nothing if `seen` has the wrong length.
pub fn mark_tiles_in_view(floor: &FloorMap, pose: &Pose, view: &View, seen: &mut [bool]) {
    if seen.len() != floor.cols() * floor.rows() {
        return;
    }
    for_each_tile_in_view(floor, pose, view, |i| seen[i] = true);
}

/// Calls `each` with the row-major index of the floor tile of every pixel of the view from
/// `pose` that shows the floor (a tile once per pixel that shows it).
fn for_each_tile_in_view(floor: &FloorMap, pose: &Pose, view: &View, mut each: impl FnMut(usize)) {
    let cols = floor.cols();
    if view.resolution == 0 {
        return;
    }
    cast(floor, pose, view, |_, _, hit| {
        if let Hit::Floor { col, row, .. } = hit {
            each(row * cols + col);
        }
    });
}

/// Which floor tiles an episode has shown, for the bound on what a world model can know of the
/// tile under the agent, which a frame shows only in part and only from near its edge (the
/// lowest pixel row meets the floor about 0.9 tiles ahead).
///
/// An observer that knows its pose and remembers every frame knows the category under it
/// exactly when that tile has been in view while the floor now in force was shown: for the
/// original floor, in any frame of the episode that showed it (it comes back after each
/// random one); for a random floor, since it was drawn. [`ViewMemory::observe`] answers that
/// after each frame.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewMemory {
    /// Per tile, the last frame (counted from the reset, 0 first) that showed it on the
    /// original floor, and on the random floor in force.
    original: Vec<Option<u32>>,
    random: Vec<Option<u32>>,
    /// Frames observed since the reset, this one included.
    frames: u32,
}

/// The row-major index of the tile under `env`'s agent.
fn agent_cell(env: &TileWorld) -> usize {
    let (col, row) = env.floor().cell_of(env.pose().x, env.pose().z);
    row * env.floor().cols() + col
}

/// What [`ViewMemory::observe`] found about the tile under the agent.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TileKnown {
    /// In view in an earlier frame of the floor in force (what a 1-step prediction can know).
    pub before: bool,
    /// In view in this frame or an earlier one of the floor in force (what a posterior can
    /// know).
    pub now: bool,
    /// Frames since the tile was last in view on the floor in force, this frame counting 0
    /// (`None`: never, so `now` is false).
    pub ago: Option<u32>,
}

impl ViewMemory {
    /// An empty memory for `env`'s floor size; call [`ViewMemory::observe`] after its reset.
    pub fn new(env: &TileWorld) -> Self {
        let n = env.floor().cols() * env.floor().rows();
        Self {
            original: vec![None; n],
            random: vec![None; n],
            frames: 0,
        }
    }

    /// Whether this memory (as it stood at an earlier frame) holds the tile under `env`'s agent
    /// on the floor in force now: the original's frames always count; a random floor's only if
    /// it was in force then too (`drawn_since`: the floor changed after that frame).
    pub fn knows(&self, env: &TileWorld, drawn_since: bool) -> bool {
        let cell = agent_cell(env);
        let seen = |v: &[Option<u32>]| v.get(cell).is_some_and(Option::is_some);
        if env.showing_original() {
            seen(&self.original)
        } else {
            !drawn_since && seen(&self.random)
        }
    }

    /// Records `env`'s current frame. Call it after `reset` with `reset = true` and after each
    /// step with `reset = false` and the step's `map_changed`.
    pub fn observe(&mut self, env: &TileWorld, reset: bool, map_changed: bool) -> TileKnown {
        if reset {
            self.original.fill(None);
            self.random.fill(None);
            self.frames = 0;
        }
        let frame = self.frames;
        self.frames += 1;
        let original = env.showing_original();
        if map_changed && !original {
            self.random.fill(None);
        }
        let seen = if original {
            &mut self.original
        } else {
            &mut self.random
        };
        let cell = agent_cell(env);
        let before = seen.get(cell).is_some_and(Option::is_some);
        for_each_tile_in_view(env.floor(), &env.pose(), &env.view(), |i| {
            if let Some(at) = seen.get_mut(i) {
                *at = Some(frame);
            }
        });
        let last = seen.get(cell).copied().flatten();
        TileKnown {
            before,
            now: last.is_some(),
            ago: last.map(|f| frame - f),
        }
    }
}

/// Whether pixel `p` is a shading of `base`: with `f = p·base / base·base`, `f` lies in
/// `[SHADE_MIN, 1]` (with a small tolerance) and `|p - f base| <= 0.02` in every channel.
pub fn matches_palette(p: [f32; 3], base: [f32; 3]) -> bool {
    let dot = p[0] * base[0] + p[1] * base[1] + p[2] * base[2];
    let norm = base[0] * base[0] + base[1] * base[1] + base[2] * base[2];
    let f = dot / norm;
    if !(SHADE_MIN - 1e-3..=1.0 + 1e-3).contains(&f) {
        return false;
    }
    (0..3).all(|i| (p[i] - f * base[i]).abs() <= 0.02)
}

/// Shares of the pixels of a `[3, res, res]` CHW image that are red tile, green tile and grey
/// wall (palette match with shading tolerance, see [`matches_palette`]); each share is
/// `count / (res * res)` and their sum is at most 1. An image of the wrong length gives zeros.
pub fn colour_shares(image: &[f32], res: usize) -> [f32; 3] {
    let plane = res * res;
    if plane == 0 || image.len() != 3 * plane {
        return [0.0; 3];
    }
    let mut counts = [0usize; 3];
    for i in 0..plane {
        let p = [image[i], image[plane + i], image[2 * plane + i]];
        for (k, base) in [RED_RGB, GREEN_RGB, WALL_RGB].into_iter().enumerate() {
            if matches_palette(p, base) {
                counts[k] += 1;
                break;
            }
        }
    }
    counts.map(|n| n as f32 / plane as f32)
}

/// The `[env.tile_world]` section.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TileWorldConfig {
    /// Side of the square room in tiles (2..=64), used when no map is given.
    pub room: usize,
    /// Image side R (8..=256).
    pub resolution: usize,
    /// Field of view in degrees (10..=170).
    pub fov_deg: f32,
    /// Eye height in tile units, in (0, wall_height).
    pub eye_height: f32,
    /// Wall height in tile units, in (0, 10].
    pub wall_height: f32,
    /// Distance shading coefficient, in [0, 10] (0 = flat colours).
    pub fog: f32,
    /// Turn per turn action in degrees, in (0, 180].
    pub turn_deg: f32,
    /// Forward step in tile units, in (0, 1].
    pub step_len: f32,
    /// Closest the agent may come to a wall, in [0, 0.5).
    pub wall_margin: f32,
    /// Probability of a red tile in random floors.
    pub red_prob: f64,
    /// Probability of a green tile in random floors (red_prob + green_prob <= 1).
    pub green_prob: f64,
    /// Original floor as rows of `.`, `R`, `G`; overrides generation and `room`.
    pub map: Option<Vec<String>>,
    /// Original floor from a file; overrides generation and `room`.
    pub map_file: Option<PathBuf>,
    /// Seed of a generated original floor shared by every agent; without it each agent draws
    /// its own from its stream.
    pub map_seed: Option<u64>,
    /// Fixed start position `(x, z)`; default: the room centre.
    pub start: Option<[f32; 2]>,
    /// Fixed start heading in degrees.
    pub start_heading_deg: f32,
}

impl Default for TileWorldConfig {
    fn default() -> Self {
        Self {
            room: 8,
            resolution: 32,
            fov_deg: 60.0,
            eye_height: 0.5,
            wall_height: 1.0,
            fog: 0.08,
            turn_deg: 30.0,
            step_len: 0.5,
            wall_margin: 0.2,
            red_prob: 0.15,
            green_prob: 0.15,
            map: None,
            map_file: None,
            map_seed: None,
            start: None,
            start_heading_deg: 0.0,
        }
    }
}

fn in_range<T: std::fmt::Display>(
    field: &str,
    v: T,
    ok: bool,
    allowed: &str,
) -> Result<(), ConfigError> {
    if ok {
        Ok(())
    } else {
        Err(ConfigError::new(
            format!("env.tile_world.{field}"),
            v,
            allowed,
        ))
    }
}

impl TileWorldConfig {
    /// Checks ranges; fields are named `env.tile_world.*`.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let s = self;
        in_range(
            "room",
            s.room,
            (2..=MAX_MAP_SIDE).contains(&s.room),
            "2..=64",
        )?;
        in_range(
            "resolution",
            s.resolution,
            (8..=256).contains(&s.resolution),
            "8..=256",
        )?;
        in_range(
            "fov_deg",
            s.fov_deg,
            (10.0..=170.0).contains(&s.fov_deg),
            "10..=170",
        )?;
        in_range(
            "wall_height",
            s.wall_height,
            s.wall_height > 0.0 && s.wall_height <= 10.0,
            "(0, 10]",
        )?;
        in_range(
            "eye_height",
            s.eye_height,
            s.eye_height > 0.0 && s.eye_height < s.wall_height,
            "(0, wall_height)",
        )?;
        in_range("fog", s.fog, (0.0..=10.0).contains(&s.fog), "[0, 10]")?;
        in_range(
            "turn_deg",
            s.turn_deg,
            s.turn_deg > 0.0 && s.turn_deg <= 180.0,
            "(0, 180]",
        )?;
        in_range(
            "step_len",
            s.step_len,
            s.step_len > 0.0 && s.step_len <= 1.0,
            "(0, 1]",
        )?;
        in_range(
            "wall_margin",
            s.wall_margin,
            s.wall_margin >= 0.0 && s.wall_margin < 0.5,
            "[0, 0.5)",
        )?;
        in_range(
            "red_prob",
            s.red_prob,
            (0.0..=1.0).contains(&s.red_prob),
            "[0, 1]",
        )?;
        in_range(
            "green_prob",
            s.green_prob,
            (0.0..=1.0).contains(&s.green_prob) && s.red_prob + s.green_prob <= 1.0,
            "[0, 1 - red_prob]",
        )?;
        in_range(
            "start_heading_deg",
            s.start_heading_deg,
            s.start_heading_deg.is_finite(),
            "a finite angle",
        )?;
        if s.map.is_some() && s.map_file.is_some() {
            return Err(ConfigError::new(
                "env.tile_world.map_file",
                s.map_file
                    .as_ref()
                    .map_or(String::new(), |p| p.display().to_string()),
                "unset when env.tile_world.map is given (one floor source)",
            ));
        }
        Ok(())
    }
}

/// The TileWorld environment of one agent.
#[derive(Debug, Clone)]
pub struct TileWorld {
    run_seed: u64,
    agent: u64,
    original: FloorMap,
    floor: FloorMap,
    showing_original: bool,
    view: View,
    turn_deg: f32,
    step_len: f32,
    margin: f32,
    red_prob: f64,
    green_prob: f64,
    volatility_every: u32,
    random_start: bool,
    start: Pose,
    pose: Pose,
    t: u64,
    map_rng: ChaCha8Rng,
    dyn_rng: ChaCha8Rng,
}

impl TileWorld {
    /// Builds agent `agent`'s TileWorld from `cfg` (validated here). Original floor: `map` rows,
    /// else `map_file`, else random from `map_seed` (the same for all agents), else from the
    /// agent's stream `(run_seed, agent, BASE_MAP_EPISODE, Map)`. Starts in the state of
    /// `reset(0)`.
    pub fn new(cfg: &EnvConfig, run_seed: u64, agent: u64) -> Result<Self, EnvError> {
        let tw = &cfg.tile_world;
        tw.validate()?;
        let original = if let Some(rows) = &tw.map {
            FloorMap::parse(rows)?
        } else if let Some(path) = &tw.map_file {
            FloorMap::from_file(path)?
        } else {
            let mut rng = match tw.map_seed {
                Some(seed) => stream(seed, 0, BASE_MAP_EPISODE, Purpose::Map),
                None => stream(run_seed, agent, BASE_MAP_EPISODE, Purpose::Map),
            };
            FloorMap::random(tw.room, tw.room, tw.red_prob, tw.green_prob, &mut rng)
        };
        let (w, d) = (original.cols() as f32, original.rows() as f32);
        let margin = tw.wall_margin.min(w / 2.0).min(d / 2.0);
        let [sx, sz] = tw.start.unwrap_or([w / 2.0, d / 2.0]);
        let inside = |v: f32, side: f32| v.is_finite() && v >= margin && v <= side - margin;
        if !(inside(sx, w) && inside(sz, d)) {
            return Err(ConfigError::new(
                "env.tile_world.start",
                format!("[{sx}, {sz}]"),
                format!(
                    "inside the room: [{margin}, {}] x [{margin}, {}]",
                    w - margin,
                    d - margin
                ),
            )
            .into());
        }
        let start = Pose {
            x: sx,
            z: sz,
            heading_deg: tw.start_heading_deg.rem_euclid(360.0),
        };
        let mut env = Self {
            run_seed,
            agent,
            floor: original.clone(),
            original,
            showing_original: true,
            view: View {
                resolution: tw.resolution,
                fov_deg: tw.fov_deg,
                eye_height: tw.eye_height,
                wall_height: tw.wall_height,
                fog: tw.fog,
            },
            turn_deg: tw.turn_deg,
            step_len: tw.step_len,
            margin,
            red_prob: tw.red_prob,
            green_prob: tw.green_prob,
            volatility_every: cfg.volatility_every,
            random_start: cfg.random_start(),
            start,
            pose: start,
            t: 0,
            map_rng: stream(run_seed, agent, 0, Purpose::Map),
            dyn_rng: stream(run_seed, agent, 0, Purpose::Dynamics),
        };
        env.reset(0);
        Ok(env)
    }

    /// The original floor.
    pub fn original(&self) -> &FloorMap {
        &self.original
    }

    /// The floor in force now.
    pub fn floor(&self) -> &FloorMap {
        &self.floor
    }

    /// Whether the floor in force is the original (not a random one of the volatility).
    pub fn showing_original(&self) -> bool {
        self.showing_original
    }

    /// The agent's pose.
    pub fn pose(&self) -> Pose {
        self.pose
    }

    /// Places the agent at `pose` (clamped into the room), e.g. for rendering chosen views.
    pub fn set_pose(&mut self, pose: Pose) {
        self.pose = Pose {
            x: self.clamp_x(pose.x),
            z: self.clamp_z(pose.z),
            heading_deg: pose.heading_deg.rem_euclid(360.0),
        };
    }

    /// The camera parameters.
    pub fn view(&self) -> View {
        self.view
    }

    /// Steps since the episode started.
    pub fn steps(&self) -> u64 {
        self.t
    }

    /// The current first-person frame `[3, R, R]`.
    pub fn frame(&self) -> Vec<f32> {
        let r = self.view.resolution;
        let mut out = vec![0.0; 3 * r * r];
        render_view(&self.floor, &self.pose, &self.view, &mut out);
        out
    }

    fn clamp_x(&self, x: f32) -> f32 {
        x.clamp(self.margin, self.floor.cols() as f32 - self.margin)
    }

    fn clamp_z(&self, z: f32) -> f32 {
        z.clamp(self.margin, self.floor.rows() as f32 - self.margin)
    }

    fn current_step(&self, map_changed: bool) -> Step {
        let tile = self.floor.at_point(self.pose.x, self.pose.z);
        Step {
            obs: self.frame(),
            category: tile.category(),
            position: [self.pose.x, self.pose.z],
            map_changed,
            task_reward: 0.0,
        }
    }
}

impl Environment for TileWorld {
    fn num_actions(&self) -> usize {
        NUM_ACTIONS
    }

    fn obs_shape(&self) -> [usize; 3] {
        [3, self.view.resolution, self.view.resolution]
    }

    fn num_categories(&self) -> usize {
        NUM_CATEGORIES
    }

    /// Restores the original floor; the pose is the configured start, or with `random_start` a
    /// uniform position in `[margin, side - margin]^2` and a uniform heading in `[0, 360)` drawn
    /// from the episode's Dynamics stream.
    fn reset(&mut self, episode: u64) -> Step {
        self.map_rng = stream(self.run_seed, self.agent, episode, Purpose::Map);
        self.dyn_rng = stream(self.run_seed, self.agent, episode, Purpose::Dynamics);
        self.floor.clone_from(&self.original);
        self.showing_original = true;
        self.t = 0;
        self.pose = if self.random_start {
            let (w, d) = (self.floor.cols() as f32, self.floor.rows() as f32);
            let x = self.margin + self.dyn_rng.random::<f32>() * (w - 2.0 * self.margin);
            let z = self.margin + self.dyn_rng.random::<f32>() * (d - 2.0 * self.margin);
            let heading_deg = (self.dyn_rng.random::<f32>() * 360.0).rem_euclid(360.0);
            Pose { x, z, heading_deg }
        } else {
            self.start
        };
        self.current_step(false)
    }

    /// Turns or moves forward (`p += step_len * (cos θ, sin θ)`, each coordinate clamped to
    /// `[margin, side - margin]`, so walls block); with `volatility_every = K > 0` the floor
    /// toggles at steps K, 2K, ...: original -> freshly drawn random floor -> original -> ...
    fn step(&mut self, action: usize) -> Step {
        match action {
            TURN_LEFT => {
                self.pose.heading_deg = (self.pose.heading_deg - self.turn_deg).rem_euclid(360.0)
            }
            TURN_RIGHT => {
                self.pose.heading_deg = (self.pose.heading_deg + self.turn_deg).rem_euclid(360.0)
            }
            FORWARD => {
                let [dx, dz] = self.pose.direction();
                self.pose.x = self.clamp_x(self.pose.x + self.step_len * dx);
                self.pose.z = self.clamp_z(self.pose.z + self.step_len * dz);
            }
            _ => tracing::warn!(action, "TileWorld: action out of range, agent stays"),
        }
        self.t += 1;
        let k = u64::from(self.volatility_every);
        let mut changed = false;
        if k > 0 && self.t.is_multiple_of(k) {
            if self.showing_original {
                self.floor = FloorMap::random(
                    self.original.cols(),
                    self.original.rows(),
                    self.red_prob,
                    self.green_prob,
                    &mut self.map_rng,
                );
            } else {
                self.floor.clone_from(&self.original);
            }
            self.showing_original = !self.showing_original;
            changed = true;
        }
        self.current_step(changed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn world(rows: &[&str]) -> TileWorld {
        let mut cfg = EnvConfig {
            kind: super::super::EnvKind::TileWorld,
            ..EnvConfig::default()
        };
        cfg.tile_world.map = Some(rows.iter().map(|r| r.to_string()).collect());
        TileWorld::new(&cfg, 0, 0).unwrap()
    }

    const PLAIN: [&str; 8] = ["........"; 8];

    fn pixel(img: &[f32], res: usize, row: usize, col: usize) -> [f32; 3] {
        let p = res * res;
        let i = row * res + col;
        [img[i], img[p + i], img[2 * p + i]]
    }

    #[test]
    fn boundary_distance_is_the_distance_to_the_nearest_tile_of_another_category() {
        let floor = FloorMap::parse(&["...", ".R.", "..."]).unwrap();
        // Inside the red tile, 0.2 from its left edge: every neighbour is neutral.
        assert!((floor.boundary_distance(1.2, 1.5).unwrap() - 0.2).abs() < 1e-6);
        // On a neutral tile diagonal to the red one: the distance to its corner.
        let d = floor.boundary_distance(0.7, 0.6).unwrap();
        assert!((d - (0.3f32).hypot(0.4)).abs() < 1e-6);
        // Red and green are both another category than neutral, neutral is not.
        let mixed = FloorMap::parse(&["RG", ".."]).unwrap();
        assert!((mixed.boundary_distance(0.5, 0.9).unwrap() - 0.1).abs() < 1e-6);
        assert!((mixed.boundary_distance(0.9, 0.5).unwrap() - 0.1).abs() < 1e-6);
        assert_eq!(
            FloorMap::parse(&["..", ".."])
                .unwrap()
                .boundary_distance(1.0, 1.0),
            None
        );
    }

    #[test]
    fn facing_a_wall_close_up_shows_grey() {
        let mut env = world(&PLAIN);
        env.set_pose(Pose {
            x: 7.9,
            z: 4.0,
            heading_deg: 0.0,
        });
        assert!((env.pose().x - 7.8).abs() < 1e-6, "clamped to the margin");
        let img = env.frame();
        let shares = colour_shares(&img, 32);
        assert_eq!(shares, [0.0, 0.0, 1.0], "the wall fills the view");
        for row in 12..20 {
            for col in 12..20 {
                let p = pixel(&img, 32, row, col);
                assert!(p[0] == p[1] && p[1] == p[2], "grey at ({row},{col}): {p:?}");
                assert!(matches_palette(p, WALL_RGB));
            }
        }
    }

    #[test]
    fn looking_at_a_red_tile_shows_red_below_the_horizon() {
        let mut rows = PLAIN.map(String::from);
        rows[4] = "...R....".into();
        let rows: Vec<&str> = rows.iter().map(|s| s.as_str()).collect();
        let mut env = world(&rows);
        env.set_pose(Pose {
            x: 1.5,
            z: 4.5,
            heading_deg: 0.0,
        });
        let img = env.frame();
        let red_rows: Vec<usize> = (0..32)
            .filter(|&r| matches_palette(pixel(&img, 32, r, 16), RED_RGB))
            .collect();
        // Floor depth eye / -v in [1.5, 2.5] covers rows 22..=24 of the centre column.
        assert_eq!(red_rows, vec![22, 23, 24]);
        for r in 0..32 {
            for c in 0..32 {
                if matches_palette(pixel(&img, 32, r, c), RED_RGB) {
                    assert!(r >= 16, "red above the horizon at ({r},{c})");
                }
            }
        }
        // Above the horizon: wall then sky; straight ahead the far wall is 6.5 tiles away.
        assert!(matches_palette(pixel(&img, 32, 15, 16), WALL_RGB));
        assert_eq!(pixel(&img, 32, 0, 16), SKY_RGB);
        let shares = colour_shares(&img, 32);
        assert!(shares[0] > 0.0 && shares[1] == 0.0 && shares[2] > 0.0);
        // Turned around, the red tile is behind the agent.
        env.set_pose(Pose {
            x: 1.5,
            z: 4.5,
            heading_deg: 180.0,
        });
        assert_eq!(colour_shares(&env.frame(), 32)[0], 0.0);
    }

    #[test]
    fn colour_shares_match_a_hand_count() {
        let res = 4;
        let plane = res * res;
        let mut img = vec![0.0f32; 3 * plane];
        let mut put = |i: usize, rgb: [f32; 3]| {
            for (ch, v) in rgb.iter().enumerate() {
                img[ch * plane + i] = *v;
            }
        };
        let scaled = |c: [f32; 3], f: f32| [c[0] * f, c[1] * f, c[2] * f];
        // 3 red (one shaded), 2 green, 4 wall (shaded), the rest sky / neutral / black.
        put(0, RED_RGB);
        put(1, scaled(RED_RGB, 0.5));
        put(2, scaled(RED_RGB, SHADE_MIN));
        put(3, GREEN_RGB);
        put(4, scaled(GREEN_RGB, 0.7));
        for i in 5..9 {
            put(i, scaled(WALL_RGB, 0.4 + 0.1 * (i - 5) as f32));
        }
        put(9, SKY_RGB);
        put(10, NEUTRAL_RGB);
        put(11, scaled(NEUTRAL_RGB, SHADE_MIN));
        put(12, [0.15, 0.15, 0.15]); // grey, darker than any wall shading: 0.15 / 0.6 < SHADE_MIN
        put(13, [1.0, 1.0, 1.0]);
        let shares = colour_shares(&img, res);
        assert_eq!(shares, [3.0 / 16.0, 2.0 / 16.0, 4.0 / 16.0]);
        assert_eq!(colour_shares(&img[1..], res), [0.0; 3]);
    }

    #[test]
    fn rendered_shares_agree_with_the_floor_and_sum_at_most_one() {
        let cfg = EnvConfig {
            kind: super::super::EnvKind::TileWorld,
            volatility_every: 5,
            ..EnvConfig::default()
        };
        let mut env = TileWorld::new(&cfg, 4, 2).unwrap();
        let mut s = env.reset(1);
        for t in 0..60 {
            let shares = colour_shares(&s.obs, 32);
            let sum: f32 = shares.iter().sum();
            assert!(sum <= 1.0 + 1e-6 && shares.iter().all(|&x| x >= 0.0));
            assert!(shares[2] > 0.0, "a wall is always visible");
            assert!(s.obs.iter().all(|&v| (0.0..=1.0).contains(&v)));
            s = env.step([2, 2, 0, 2, 1][t % 5]);
        }
        // An all-red floor: every floor pixel is red, and with the wall and the sky nothing else.
        let mut env = world(&["RRRR"; 4]);
        env.set_pose(Pose {
            x: 2.0,
            z: 2.0,
            heading_deg: 45.0,
        });
        let img = env.frame();
        let shares = colour_shares(&img, 32);
        let sky = (0..1024)
            .filter(|&i| pixel(&img, 32, i / 32, i % 32) == SKY_RGB)
            .count() as f32
            / 1024.0;
        assert!((shares[0] + shares[2] + sky - 1.0).abs() < 1e-6);
        assert!(shares[0] > 0.25);
    }

    #[test]
    fn actions_turn_and_move_and_walls_block() {
        let mut env = world(&["..R.", "....", "G...", "...."]);
        env.set_pose(Pose {
            x: 2.0,
            z: 2.0,
            heading_deg: 0.0,
        });
        let s = env.step(TURN_RIGHT);
        assert_eq!(env.pose().heading_deg, 30.0);
        assert_eq!(s.position, [2.0, 2.0]);
        env.step(TURN_LEFT);
        env.step(TURN_LEFT);
        assert_eq!(env.pose().heading_deg, 330.0);
        env.set_pose(Pose {
            x: 2.5,
            z: 1.5,
            heading_deg: 270.0,
        });
        let s = env.step(FORWARD);
        assert!((s.position[0] - 2.5).abs() < 1e-5 && (s.position[1] - 1.0).abs() < 1e-5);
        let s = env.step(FORWARD);
        assert!((s.position[1] - 0.5).abs() < 1e-5);
        assert_eq!(s.category, 1, "on the red tile (2, 0)");
        let s = env.step(FORWARD);
        assert!((s.position[1] - 0.2).abs() < 1e-5, "stopped at the margin");
        let s = env.step(FORWARD);
        assert!((s.position[1] - 0.2).abs() < 1e-5, "the wall blocks");
        env.set_pose(Pose {
            x: 0.5,
            z: 2.5,
            heading_deg: 0.0,
        });
        assert_eq!(env.step(9).category, 2, "bad action: stays on green");
        assert_eq!(env.step(TURN_LEFT).category, 2);
    }

    #[test]
    fn same_seed_same_frames() {
        let cfg = EnvConfig {
            kind: super::super::EnvKind::TileWorld,
            volatility_every: 7,
            ..EnvConfig::default()
        };
        let run = |agent, episode| {
            let mut env = TileWorld::new(&cfg, 9, agent).unwrap();
            let mut steps = vec![env.reset(episode)];
            for t in 0..30 {
                steps.push(env.step([2, 2, 1, 2, 0, 2][t % 6]));
            }
            steps
        };
        assert_eq!(run(0, 3), run(0, 3));
        assert_ne!(run(0, 3), run(0, 4));
        assert_ne!(run(0, 3), run(1, 3));
    }

    #[test]
    fn volatility_toggles_every_k_steps() {
        let k = 3u64;
        let cfg = EnvConfig {
            kind: super::super::EnvKind::TileWorld,
            volatility_every: k as u32,
            ..EnvConfig::default()
        };
        let mut env = TileWorld::new(&cfg, 1, 0).unwrap();
        assert!(!env.reset(0).map_changed);
        let mut randoms = Vec::new();
        for t in 1..=24u64 {
            let s = env.step((t % 3) as usize);
            assert_eq!(s.map_changed, t.is_multiple_of(k), "step {t}");
            let period = t / k;
            if period.is_multiple_of(2) {
                assert_eq!(env.floor(), env.original(), "step {t}: original");
            } else {
                assert_ne!(env.floor(), env.original(), "step {t}: random");
                if t.is_multiple_of(k) {
                    randoms.push(env.floor().clone());
                }
            }
        }
        assert_eq!(randoms.len(), 4);
        assert_ne!(randoms[0], randoms[1], "each random floor is fresh");
        let static_cfg = EnvConfig {
            kind: super::super::EnvKind::TileWorld,
            ..EnvConfig::default()
        };
        let mut env = TileWorld::new(&static_cfg, 1, 0).unwrap();
        for t in 0..50 {
            assert!(!env.step(t % 3).map_changed);
        }
        assert_eq!(env.floor(), env.original());
    }

    #[test]
    fn the_tiles_marked_in_view_are_the_tiles_the_frame_shows() {
        // One red tile on a neutral floor: it is marked iff some pixel of the frame is red.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let (mut shown, mut hidden) = (0, 0);
        for _ in 0..300 {
            let (col, row) = (rng.random_range(0..8usize), rng.random_range(0..8usize));
            let mut rows = PLAIN.map(String::from);
            rows[row].replace_range(col..col + 1, "R");
            let rows: Vec<&str> = rows.iter().map(|s| s.as_str()).collect();
            let mut env = world(&rows);
            env.set_pose(Pose {
                x: rng.random_range(0.2..7.8),
                z: rng.random_range(0.2..7.8),
                heading_deg: rng.random_range(0.0..360.0),
            });
            let mut seen = vec![false; 64];
            mark_tiles_in_view(env.floor(), &env.pose(), &env.view(), &mut seen);
            let red = colour_shares(&env.frame(), 32)[0] > 0.0;
            assert_eq!(
                seen[row * 8 + col],
                red,
                "tile ({col}, {row}) at {:?}",
                env.pose()
            );
            if red { shown += 1 } else { hidden += 1 }
        }
        assert!(
            shown > 30 && hidden > 30,
            "both cases drawn: {shown} / {hidden}"
        );
    }

    #[test]
    fn the_view_memory_knows_a_tile_once_it_was_in_view_on_the_floor_in_force() {
        let cfg = EnvConfig {
            kind: super::super::EnvKind::TileWorld,
            volatility_every: 2,
            random_start: Some(false),
            ..EnvConfig::default()
        };
        let mut env = TileWorld::new(&cfg, 3, 0).unwrap();
        env.reset(0);
        env.set_pose(Pose {
            x: 1.5,
            z: 4.5,
            heading_deg: 0.0,
        });
        let mut mem = ViewMemory::new(&env);
        // The agent's own tile (1, 4) lies below the lowest pixel row (0.9 tiles ahead).
        let k = mem.observe(&env, true, false);
        assert_eq!((k.before, k.now, k.ago), (false, false, None));
        // One step forward puts it on (2, 4) at x = 2.0, which the first frame showed; its far
        // half is still in view (the lowest row meets the floor at x = 2.9), so it was last in
        // view 0 frames ago.
        let s = env.step(FORWARD);
        assert!(!s.map_changed);
        assert_eq!(env.floor().cell_of(env.pose().x, env.pose().z), (2, 4));
        let k = mem.observe(&env, false, s.map_changed);
        assert_eq!((k.before, k.now, k.ago), (true, true, Some(0)));
        // A random floor at step 2: nothing of it has been seen before this frame.
        let s = env.step(TURN_LEFT);
        assert!(s.map_changed && !env.showing_original());
        assert!(!mem.observe(&env, false, true).before);
        env.step(TURN_RIGHT);
        // The original floor comes back at step 4: what its frames showed is remembered.
        let s = env.step(TURN_RIGHT);
        assert!(s.map_changed && env.showing_original());
        env.set_pose(Pose {
            x: 2.5,
            z: 4.5,
            heading_deg: 300.0,
        });
        let k = mem.observe(&env, false, true);
        // Frame 1 showed it last (frame 2 showed the random floor); this is frame 3.
        assert_eq!(
            (k.before, k.ago),
            (true, Some(2)),
            "(2, 4) was seen at frame 1"
        );
        // A reset forgets everything.
        env.reset(1);
        env.set_pose(Pose {
            x: 2.5,
            z: 4.5,
            heading_deg: 180.0,
        });
        assert!(!mem.observe(&env, true, false).before);
    }

    #[test]
    fn starts_are_fixed_or_random_inside_the_room() {
        let mut cfg = EnvConfig {
            kind: super::super::EnvKind::TileWorld,
            ..EnvConfig::default()
        };
        let mut env = TileWorld::new(&cfg, 0, 0).unwrap();
        let s = env.reset(5);
        assert_eq!(s.position, [4.0, 4.0]);
        assert_eq!(env.pose().heading_deg, 0.0);
        cfg.random_start = Some(true);
        let mut env = TileWorld::new(&cfg, 0, 0).unwrap();
        let mut headings = Vec::new();
        for e in 0..100 {
            let s = env.reset(e);
            assert!(s.position.iter().all(|&v| (0.2..=7.8).contains(&v)));
            headings.push(env.pose().heading_deg);
        }
        assert!(headings.iter().any(|&h| h < 90.0) && headings.iter().any(|&h| h > 270.0));
        cfg.tile_world.start = Some([9.0, 1.0]);
        assert!(matches!(
            TileWorld::new(&cfg, 0, 0),
            Err(EnvError::Config(ConfigError { ref field, .. })) if field == "env.tile_world.start"
        ));
    }

    #[test]
    fn bad_configs_and_maps_are_errors() {
        let bad = |f: fn(&mut TileWorldConfig)| {
            let mut cfg = EnvConfig {
                kind: super::super::EnvKind::TileWorld,
                ..EnvConfig::default()
            };
            f(&mut cfg.tile_world);
            TileWorld::new(&cfg, 0, 0).unwrap_err()
        };
        let field = |e: EnvError| match e {
            EnvError::Config(c) => c.field,
            other => panic!("expected config error, got {other:?}"),
        };
        assert_eq!(field(bad(|c| c.room = 1)), "env.tile_world.room");
        assert_eq!(
            field(bad(|c| c.resolution = 4)),
            "env.tile_world.resolution"
        );
        assert_eq!(
            field(bad(|c| c.fov_deg = f32::NAN)),
            "env.tile_world.fov_deg"
        );
        assert_eq!(
            field(bad(|c| c.eye_height = 1.5)),
            "env.tile_world.eye_height"
        );
        assert_eq!(
            field(bad(|c| c.green_prob = 0.9)),
            "env.tile_world.green_prob"
        );
        assert_eq!(field(bad(|c| c.step_len = 0.0)), "env.tile_world.step_len");
        assert!(matches!(
            bad(|c| c.map = Some(vec!["..".into(), ".".into()])),
            EnvError::Map(MapError::Ragged {
                row: 1,
                len: 1,
                expected: 2
            })
        ));
        assert!(matches!(
            bad(|c| c.map = Some(vec![".x".into()])),
            EnvError::Map(MapError::UnknownTile {
                letter: 'x',
                row: 0,
                col: 1,
                ..
            })
        ));
        assert!(matches!(
            bad(|c| c.map_file = Some("/nonexistent/pepper/floor.txt".into())),
            EnvError::Map(MapError::Io { .. })
        ));
    }
}
