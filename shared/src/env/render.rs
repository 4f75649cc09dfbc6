//! PNG renderers: FrozenLake maps with the agent, TileWorld first-person views (upscaled) and
//! TileWorld top-down maps with the agent's position and heading.
//!
//! Each renderer has an in-memory form returning an [`RgbImage`] (for composing figures) and a
//! `render_*_png` form writing a PNG file.

use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use super::maps::{LakeMap, Tile};
use super::tile_world::{Floor, FloorMap, Pose, WALL_RGB};

/// Largest width or height of a rendered image in pixels.
pub const MAX_IMAGE_SIDE: u32 = 16_384;

/// Why an image could not be rendered or written.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    /// The output file could not be created.
    #[error("cannot create {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// PNG encoding (or writing) failed.
    #[error("cannot write PNG {path}: {source}")]
    Encode {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: png::EncodingError,
    },
    /// An input image has the wrong number of values.
    #[error("image has {got} values, expected {expected} (3 x {res} x {res})")]
    BadImage {
        /// Values expected.
        expected: usize,
        /// Values given.
        got: usize,
        /// Resolution given.
        res: usize,
    },
    /// A scale or cell size of 0, or an image larger than [`MAX_IMAGE_SIDE`].
    #[error(
        "image of {width} x {height} pixels (scale {scale}) is not allowed: 1..={max} per side"
    )]
    Size {
        /// Width requested.
        width: u64,
        /// Height requested.
        height: u64,
        /// Scale or cell size requested.
        scale: u32,
        /// The limit.
        max: u32,
    },
}

/// An 8-bit RGB image, row-major, 3 bytes per pixel.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RgbImage {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// `height * width * 3` bytes.
    pub data: Vec<u8>,
}

impl RgbImage {
    /// A `width x height` image filled with `rgb`; checks the size limits.
    pub fn new(width: u64, height: u64, scale: u32, rgb: [u8; 3]) -> Result<Self, RenderError> {
        let max = u64::from(MAX_IMAGE_SIDE);
        if scale == 0 || width == 0 || height == 0 || width > max || height > max {
            return Err(RenderError::Size {
                width,
                height,
                scale,
                max: MAX_IMAGE_SIDE,
            });
        }
        let (width, height) = (width as u32, height as u32);
        let data = rgb
            .iter()
            .copied()
            .cycle()
            .take(width as usize * height as usize * 3)
            .collect();
        Ok(Self {
            width,
            height,
            data,
        })
    }

    /// The pixel at (`x`, `y`), or `None` outside.
    pub fn pixel(&self, x: u32, y: u32) -> Option<[u8; 3]> {
        if x < self.width && y < self.height {
            let i = (y as usize * self.width as usize + x as usize) * 3;
            Some([self.data[i], self.data[i + 1], self.data[i + 2]])
        } else {
            None
        }
    }

    /// Sets the pixel at (`x`, `y`); ignored outside.
    pub fn put(&mut self, x: i64, y: i64, rgb: [u8; 3]) {
        if x >= 0 && y >= 0 && x < i64::from(self.width) && y < i64::from(self.height) {
            let i = (y as usize * self.width as usize + x as usize) * 3;
            self.data[i..i + 3].copy_from_slice(&rgb);
        }
    }

    /// Fills the rectangle `[x0, x1) x [y0, y1)` (clipped).
    pub fn fill_rect(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, rgb: [u8; 3]) {
        for y in y0.max(0)..y1.min(i64::from(self.height)) {
            for x in x0.max(0)..x1.min(i64::from(self.width)) {
                self.put(x, y, rgb);
            }
        }
    }

    /// Fills the disc of radius `r` centred at (`cx`, `cy`) (pixel centres inside the disc).
    pub fn fill_disc(&mut self, cx: f32, cy: f32, r: f32, rgb: [u8; 3]) {
        let (x0, x1) = ((cx - r).floor() as i64, (cx + r).ceil() as i64);
        let (y0, y1) = ((cy - r).floor() as i64, (cy + r).ceil() as i64);
        for y in y0..=y1 {
            for x in x0..=x1 {
                let (dx, dy) = (x as f32 + 0.5 - cx, y as f32 + 0.5 - cy);
                if dx * dx + dy * dy <= r * r {
                    self.put(x, y, rgb);
                }
            }
        }
    }

    /// Draws a line of width `2 r` from (`x0`, `y0`) to (`x1`, `y1`) as a chain of discs.
    pub fn draw_line(&mut self, (x0, y0): (f32, f32), (x1, y1): (f32, f32), r: f32, rgb: [u8; 3]) {
        let len = ((x1 - x0).powi(2) + (y1 - y0).powi(2)).sqrt();
        let n = (len * 2.0).ceil().max(1.0) as usize;
        for i in 0..=n {
            let s = i as f32 / n as f32;
            self.fill_disc(x0 + s * (x1 - x0), y0 + s * (y1 - y0), r.max(0.5), rgb);
        }
    }

    /// Writes the image as an 8-bit RGB PNG.
    pub fn write_png(&self, path: &Path) -> Result<(), RenderError> {
        let file = File::create(path).map_err(|source| RenderError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let encode = |source| RenderError::Encode {
            path: path.to_path_buf(),
            source,
        };
        let mut enc = png::Encoder::new(BufWriter::new(file), self.width, self.height);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut writer = enc.write_header().map_err(encode)?;
        writer.write_image_data(&self.data).map_err(encode)?;
        writer.finish().map_err(encode)
    }
}

/// `[0, 1]` colour to 8 bits: `round(255 * clamp(v, 0, 1))`.
pub fn to_u8(rgb: [f32; 3]) -> [u8; 3] {
    rgb.map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)
}

/// FrozenLake tile colours.
pub fn lake_tile_rgb(tile: Tile) -> [u8; 3] {
    match tile {
        Tile::Start => [176, 214, 240],
        Tile::Frozen => [214, 236, 250],
        Tile::Hole => [28, 44, 84],
        Tile::SubGoal => [245, 170, 60],
        Tile::Goal => [70, 180, 90],
    }
}

/// Colour of the agent marker.
pub const AGENT_RGB: [u8; 3] = [220, 30, 40];
/// Colour of grid lines.
pub const GRID_RGB: [u8; 3] = [120, 140, 160];

/// A FrozenLake map as an image of `cell_px`-pixel cells (grid lines when `cell_px >= 6`), the
/// agent at `agent = [col, row]` (as [`Step::position`](super::Step::position)) drawn as a
/// red disc.
pub fn frozen_lake_image(
    map: &LakeMap,
    agent: Option<[usize; 2]>,
    cell_px: u32,
) -> Result<RgbImage, RenderError> {
    let cell = u64::from(cell_px);
    let mut img = RgbImage::new(
        map.cols() as u64 * cell,
        map.rows() as u64 * cell,
        cell_px,
        GRID_RGB,
    )?;
    let c = i64::from(cell_px);
    let gap = i64::from(cell_px >= 6);
    for row in 0..map.rows() {
        for col in 0..map.cols() {
            let tile = map.get(row, col).unwrap_or(Tile::Frozen);
            let (x, y) = (col as i64 * c, row as i64 * c);
            img.fill_rect(x + gap, y + gap, x + c, y + c, lake_tile_rgb(tile));
        }
    }
    if let Some([col, row]) = agent {
        let half = cell_px as f32 / 2.0;
        img.fill_disc(
            col as f32 * cell_px as f32 + half,
            row as f32 * cell_px as f32 + half,
            0.35 * cell_px as f32,
            AGENT_RGB,
        );
    }
    Ok(img)
}

/// Writes [`frozen_lake_image`] to `path` as PNG.
pub fn render_frozen_lake_png(
    map: &LakeMap,
    agent: Option<[usize; 2]>,
    cell_px: u32,
    path: &Path,
) -> Result<(), RenderError> {
    frozen_lake_image(map, agent, cell_px)?.write_png(path)
}

/// A TileWorld first-person view `obs: [3, res, res]` (CHW, `[0, 1]`) upscaled `scale` times
/// (nearest neighbour).
pub fn tile_world_view_image(obs: &[f32], res: usize, scale: u32) -> Result<RgbImage, RenderError> {
    let plane = res * res;
    if obs.len() != 3 * plane || res == 0 {
        return Err(RenderError::BadImage {
            expected: 3 * plane,
            got: obs.len(),
            res,
        });
    }
    let side = res as u64 * u64::from(scale);
    let mut img = RgbImage::new(side, side, scale, [0, 0, 0])?;
    let s = i64::from(scale);
    for row in 0..res {
        for col in 0..res {
            let i = row * res + col;
            let rgb = to_u8([obs[i], obs[plane + i], obs[2 * plane + i]]);
            let (x, y) = (col as i64 * s, row as i64 * s);
            img.fill_rect(x, y, x + s, y + s, rgb);
        }
    }
    Ok(img)
}

/// Writes [`tile_world_view_image`] to `path` as PNG.
pub fn render_tile_world_view_png(
    obs: &[f32],
    res: usize,
    scale: u32,
    path: &Path,
) -> Result<(), RenderError> {
    tile_world_view_image(obs, res, scale)?.write_png(path)
}

/// Colour of the agent in top-down maps.
pub const TOPDOWN_AGENT_RGB: [u8; 3] = [30, 40, 140];

/// A TileWorld floor seen from above: `cell_px`-pixel tiles inside a grey wall border of
/// `max(2, cell_px / 4)` pixels, x to the right and z downward; the agent (if given) as a dark
/// blue disc with a line along its heading.
pub fn tile_world_topdown_image(
    floor: &FloorMap,
    pose: Option<&Pose>,
    cell_px: u32,
) -> Result<RgbImage, RenderError> {
    let border = u64::from((cell_px / 4).max(2));
    let cell = u64::from(cell_px);
    let mut img = RgbImage::new(
        floor.cols() as u64 * cell + 2 * border,
        floor.rows() as u64 * cell + 2 * border,
        cell_px,
        to_u8(WALL_RGB),
    )?;
    let (b, c) = (border as i64, i64::from(cell_px));
    let line = [96, 96, 96];
    img.fill_rect(
        b,
        b,
        b + floor.cols() as i64 * c,
        b + floor.rows() as i64 * c,
        line,
    );
    let gap = i64::from(cell_px >= 6);
    for row in 0..floor.rows() {
        for col in 0..floor.cols() {
            let tile = floor.get(col, row).unwrap_or(Floor::Neutral);
            let (x, y) = (b + col as i64 * c, b + row as i64 * c);
            img.fill_rect(x + gap, y + gap, x + c, y + c, to_u8(tile.rgb()));
        }
    }
    if let Some(p) = pose {
        let cf = cell_px as f32;
        let (cx, cy) = (b as f32 + p.x * cf, b as f32 + p.z * cf);
        let [dx, dz] = p.direction();
        let tip = (cx + 0.6 * cf * dx, cy + 0.6 * cf * dz);
        img.draw_line((cx, cy), tip, (cf / 14.0).max(0.5), TOPDOWN_AGENT_RGB);
        img.fill_disc(cx, cy, (0.22 * cf).max(1.0), TOPDOWN_AGENT_RGB);
    }
    Ok(img)
}

/// Writes [`tile_world_topdown_image`] to `path` as PNG.
pub fn render_tile_world_topdown_png(
    floor: &FloorMap,
    pose: Option<&Pose>,
    cell_px: u32,
    path: &Path,
) -> Result<(), RenderError> {
    tile_world_topdown_image(floor, pose, cell_px)?.write_png(path)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::tile_world::{GREEN_RGB, NEUTRAL_RGB, RED_RGB, SKY_RGB, View, render_view};

    fn read_png(path: &Path) -> (u32, u32, Vec<u8>) {
        let decoder = png::Decoder::new(File::open(path).unwrap());
        let mut reader = decoder.read_info().unwrap();
        let mut buf = vec![0; reader.output_buffer_size()];
        let info = reader.next_frame(&mut buf).unwrap();
        assert_eq!(info.color_type, png::ColorType::Rgb);
        buf.truncate(info.buffer_size());
        (info.width, info.height, buf)
    }

    #[test]
    fn frozen_lake_png_has_tile_colours_and_the_agent() {
        let map = LakeMap::parse(&["SFH", "FUF", "HFG"]).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("lake.png");
        render_frozen_lake_png(&map, Some([2, 1]), 10, &path).unwrap();
        let (w, h, data) = read_png(&path);
        assert_eq!((w, h), (30, 30));
        let img = RgbImage {
            width: w,
            height: h,
            data,
        };
        assert_eq!(img.pixel(5, 5), Some(lake_tile_rgb(Tile::Start)));
        assert_eq!(img.pixel(25, 5), Some(lake_tile_rgb(Tile::Hole)));
        assert_eq!(img.pixel(15, 15), Some(lake_tile_rgb(Tile::SubGoal)));
        assert_eq!(img.pixel(25, 25), Some(lake_tile_rgb(Tile::Goal)));
        assert_eq!(img.pixel(25, 15), Some(AGENT_RGB), "agent at col 2, row 1");
        assert_eq!(img.pixel(0, 0), Some(GRID_RGB));
        // Cell size 1: one pixel per tile, no grid.
        let small = frozen_lake_image(&map, None, 1).unwrap();
        assert_eq!((small.width, small.height), (3, 3));
        assert_eq!(small.pixel(2, 0), Some(lake_tile_rgb(Tile::Hole)));
    }

    #[test]
    fn view_png_upscales_pixels() {
        let floor = FloorMap::parse(&["RRRR", "RRRR", "GGGG", "...."]).unwrap();
        let view = View {
            resolution: 16,
            fov_deg: 60.0,
            eye_height: 0.5,
            wall_height: 1.0,
            fog: 0.0,
        };
        let mut obs = vec![0.0; 3 * 256];
        let pose = Pose {
            x: 2.0,
            z: 0.5,
            heading_deg: 0.0,
        };
        render_view(&floor, &pose, &view, &mut obs);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("view.png");
        render_tile_world_view_png(&obs, 16, 4, &path).unwrap();
        let (w, h, data) = read_png(&path);
        assert_eq!((w, h), (64, 64));
        let img = RgbImage {
            width: w,
            height: h,
            data,
        };
        for (x, y) in [(0, 0), (3, 3), (40, 10)] {
            let (col, row) = (x / 4, y / 4);
            let i = (row * 16 + col) as usize;
            let want = to_u8([obs[i], obs[256 + i], obs[512 + i]]);
            assert_eq!(img.pixel(x, y), Some(want));
        }
        // No fog: the bottom row in the middle shows the red floor at full colour.
        assert_eq!(img.pixel(32, 63), Some(to_u8(RED_RGB)));
        assert_eq!(img.pixel(32, 0), Some(to_u8(SKY_RGB)));
        assert!(matches!(
            tile_world_view_image(&obs[..10], 16, 4),
            Err(RenderError::BadImage { got: 10, .. })
        ));
        assert!(matches!(
            tile_world_view_image(&obs, 16, 0),
            Err(RenderError::Size { .. })
        ));
    }

    #[test]
    fn topdown_png_shows_walls_floor_and_heading() {
        let floor = FloorMap::parse(&["R...", "....", "...G"]).unwrap();
        let pose = Pose {
            x: 2.0,
            z: 1.5,
            heading_deg: 0.0,
        };
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("top.png");
        render_tile_world_topdown_png(&floor, Some(&pose), 20, &path).unwrap();
        let (w, h, data) = read_png(&path);
        // 4 x 3 tiles of 20 px plus a 5 px wall border on each side.
        assert_eq!((w, h), (90, 70));
        let img = RgbImage {
            width: w,
            height: h,
            data,
        };
        assert_eq!(img.pixel(0, 0), Some(to_u8(WALL_RGB)));
        assert_eq!(img.pixel(15, 15), Some(to_u8(RED_RGB)));
        assert_eq!(img.pixel(75, 55), Some(to_u8(GREEN_RGB)));
        assert_eq!(img.pixel(35, 55), Some(to_u8(NEUTRAL_RGB)));
        // Agent at (5 + 40, 5 + 30); the heading line points along +x.
        assert_eq!(img.pixel(45, 35), Some(TOPDOWN_AGENT_RGB));
        assert_eq!(img.pixel(55, 35), Some(TOPDOWN_AGENT_RGB));
        assert_ne!(img.pixel(35, 35), Some(TOPDOWN_AGENT_RGB));
    }

    #[test]
    fn write_errors_are_values() {
        let map = LakeMap::parse(&["SG"]).unwrap();
        let bad = Path::new("/nonexistent/pepper/dir/x.png");
        assert!(matches!(
            render_frozen_lake_png(&map, None, 8, bad),
            Err(RenderError::Io { .. })
        ));
        assert!(matches!(
            frozen_lake_image(&map, None, 20_000),
            Err(RenderError::Size { .. })
        ));
    }
}
