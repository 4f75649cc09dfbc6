//! Grid maps: FrozenLake tile maps (`S F H G` plus `U`) and TileWorld floor maps (`. R G`), their
//! parsing from row strings or files, and gymnasium-style random map generation.

use std::collections::VecDeque;
use std::fmt;
use std::path::{Path, PathBuf};

use rand::Rng;

/// Largest number of rows or columns a map may have.
pub const MAX_MAP_SIDE: usize = 64;

/// How many random boards [`LakeMap::generate`] draws before giving up.
pub const MAX_GENERATION_ATTEMPTS: usize = 100_000;

/// Why a map could not be read, parsed or generated.
#[derive(Debug, thiserror::Error)]
pub enum MapError {
    /// The map has no rows, or its first row is empty.
    #[error("the map is empty")]
    Empty,
    /// A row's length differs from the first row's.
    #[error("map row {row} (0-based) has {len} tiles, expected {expected} like row 0")]
    Ragged {
        /// 0-based row index.
        row: usize,
        /// Length found.
        len: usize,
        /// Length of row 0.
        expected: usize,
    },
    /// A letter that is not a tile of this kind of map.
    #[error(
        "unknown tile letter {letter:?} at row {row}, column {col} (0-based); allowed: {allowed}"
    )]
    UnknownTile {
        /// The letter found.
        letter: char,
        /// 0-based row index.
        row: usize,
        /// 0-based column index (in characters).
        col: usize,
        /// The letters this kind of map accepts.
        allowed: &'static str,
    },
    /// A FrozenLake map without an `S` tile.
    #[error("the map has no start tile `S`")]
    NoStart,
    /// A FrozenLake map with more than one `S` tile.
    #[error(
        "the map has more than one start tile `S`: at row {first_row}, column {first_col} and at row {row}, column {col} (0-based)"
    )]
    MultipleStarts {
        /// Row of the first `S`.
        first_row: usize,
        /// Column of the first `S`.
        first_col: usize,
        /// Row of the second `S`.
        row: usize,
        /// Column of the second `S`.
        col: usize,
    },
    /// More rows or columns than [`MAX_MAP_SIDE`].
    #[error("the map is {rows} x {cols}; at most {max} rows and {max} columns are allowed")]
    TooLarge {
        /// Number of rows.
        rows: usize,
        /// Number of columns.
        cols: usize,
        /// The limit.
        max: usize,
    },
    /// The map file could not be read.
    #[error("cannot read map file {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// Random generation cannot satisfy the request (board too small, too many sub-goals).
    #[error("cannot generate a {rows} x {cols} map with {subgoals} sub-goals: {reason}")]
    Infeasible {
        /// Rows requested.
        rows: usize,
        /// Columns requested.
        cols: usize,
        /// Sub-goals requested.
        subgoals: usize,
        /// Why.
        reason: &'static str,
    },
    /// No valid board was drawn in [`MAX_GENERATION_ATTEMPTS`] attempts.
    #[error(
        "no {rows} x {cols} map with a start-goal path and {subgoals} sub-goals found in {attempts} random boards at frozen_prob {frozen_prob}; raise frozen_prob"
    )]
    GenerationFailed {
        /// Rows requested.
        rows: usize,
        /// Columns requested.
        cols: usize,
        /// Sub-goals requested.
        subgoals: usize,
        /// Frozen probability used.
        frozen_prob: f64,
        /// Boards drawn.
        attempts: usize,
    },
}

/// Reads a map file: one row per line; surrounding whitespace of each line and blank trailing lines
/// are ignored.
pub fn read_map_file(path: &Path) -> Result<Vec<String>, MapError> {
    let text = std::fs::read_to_string(path).map_err(|source| MapError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let mut rows: Vec<String> = text.lines().map(|l| l.trim().to_string()).collect();
    while rows.last().is_some_and(|r| r.is_empty()) {
        rows.pop();
    }
    Ok(rows)
}

/// Parses rectangular rows of letters with `letter -> tile`, checking shape and size.
/// Returns `(rows, cols, tiles)` with tiles in row-major order.
pub(crate) fn parse_grid<T, S: AsRef<str>>(
    rows: &[S],
    allowed: &'static str,
    tile_of: impl Fn(char) -> Option<T>,
) -> Result<(usize, usize, Vec<T>), MapError> {
    let Some(first) = rows.first() else {
        return Err(MapError::Empty);
    };
    let cols = first.as_ref().chars().count();
    if cols == 0 {
        return Err(MapError::Empty);
    }
    let mut tiles = Vec::with_capacity(rows.len() * cols);
    for (r, row) in rows.iter().enumerate() {
        let row = row.as_ref();
        let len = row.chars().count();
        if len != cols {
            return Err(MapError::Ragged {
                row: r,
                len,
                expected: cols,
            });
        }
        for (c, letter) in row.chars().enumerate() {
            let tile = tile_of(letter).ok_or(MapError::UnknownTile {
                letter,
                row: r,
                col: c,
                allowed,
            })?;
            tiles.push(tile);
        }
    }
    if rows.len() > MAX_MAP_SIDE || cols > MAX_MAP_SIDE {
        return Err(MapError::TooLarge {
            rows: rows.len(),
            cols,
            max: MAX_MAP_SIDE,
        });
    }
    Ok((rows.len(), cols, tiles))
}

/// One FrozenLake tile.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Tile {
    /// `S`: the start tile (frozen).
    Start,
    /// `F`: frozen.
    Frozen,
    /// `H`: hole.
    Hole,
    /// `U`: sub-goal.
    SubGoal,
    /// `G`: goal.
    Goal,
}

impl Tile {
    /// Letters accepted in FrozenLake maps.
    pub const ALLOWED: &'static str = "S (start), F (frozen), H (hole), U (sub-goal), G (goal)";

    /// The tile for a map letter.
    pub fn from_letter(c: char) -> Option<Self> {
        match c {
            'S' => Some(Self::Start),
            'F' => Some(Self::Frozen),
            'H' => Some(Self::Hole),
            'U' => Some(Self::SubGoal),
            'G' => Some(Self::Goal),
            _ => None,
        }
    }

    /// The map letter of this tile.
    pub fn letter(self) -> char {
        match self {
            Self::Start => 'S',
            Self::Frozen => 'F',
            Self::Hole => 'H',
            Self::SubGoal => 'U',
            Self::Goal => 'G',
        }
    }

    /// Observation category: 0 frozen (S counts as frozen), 1 hole, 2 sub-goal, 3 goal.
    pub fn category(self) -> usize {
        match self {
            Self::Start | Self::Frozen => 0,
            Self::Hole => 1,
            Self::SubGoal => 2,
            Self::Goal => 3,
        }
    }

    /// Whether the tile counts as frozen (`S` or `F`).
    pub fn is_frozen(self) -> bool {
        matches!(self, Self::Start | Self::Frozen)
    }
}

/// A rectangular FrozenLake map in row-major order; row 0 is the top row, rows increase downward.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LakeMap {
    rows: usize,
    cols: usize,
    tiles: Vec<Tile>,
}

impl LakeMap {
    /// Parses gymnasium-style rows (`"SFFF"`, `"FHFH"`, ...; `U` marks a sub-goal). Exactly one `S`
    /// is required; at most [`MAX_MAP_SIDE`] rows and columns.
    pub fn parse<S: AsRef<str>>(rows: &[S]) -> Result<Self, MapError> {
        let (nrow, ncol, tiles) = parse_grid(rows, Tile::ALLOWED, Tile::from_letter)?;
        let map = Self {
            rows: nrow,
            cols: ncol,
            tiles,
        };
        let mut start: Option<(usize, usize)> = None;
        for (i, t) in map.tiles.iter().enumerate() {
            if *t == Tile::Start {
                let (row, col) = (i / ncol, i % ncol);
                if let Some((first_row, first_col)) = start {
                    return Err(MapError::MultipleStarts {
                        first_row,
                        first_col,
                        row,
                        col,
                    });
                }
                start = Some((row, col));
            }
        }
        if start.is_none() {
            return Err(MapError::NoStart);
        }
        Ok(map)
    }

    /// Reads and parses a map file (see [`read_map_file`] and [`LakeMap::parse`]).
    pub fn from_file(path: &Path) -> Result<Self, MapError> {
        Self::parse(&read_map_file(path)?)
    }

    /// A random map as gymnasium's `generate_random_map`, generalised to `rows x cols`: each tile
    /// frozen with probability `frozen_prob`, else a hole; `S` at (0, 0), `G` at the bottom-right;
    /// boards are redrawn until a 4-neighbour path over non-hole tiles joins S and G (and at least
    /// `subgoals` frozen tiles other than S and G exist). Then `subgoals` distinct frozen tiles
    /// are turned into sub-goals `U`, chosen uniformly at random.
    pub fn generate(
        rows: usize,
        cols: usize,
        frozen_prob: f64,
        subgoals: usize,
        rng: &mut impl Rng,
    ) -> Result<Self, MapError> {
        let infeasible = |reason| MapError::Infeasible {
            rows,
            cols,
            subgoals,
            reason,
        };
        if rows == 0 || cols == 0 || rows * cols < 2 {
            return Err(infeasible("the board needs at least 2 tiles for S and G"));
        }
        if rows > MAX_MAP_SIDE || cols > MAX_MAP_SIDE {
            return Err(MapError::TooLarge {
                rows,
                cols,
                max: MAX_MAP_SIDE,
            });
        }
        if subgoals > rows * cols - 2 {
            return Err(infeasible("more sub-goals than tiles other than S and G"));
        }
        if !(frozen_prob > 0.0 && frozen_prob <= 1.0) {
            return Err(infeasible("frozen_prob must lie in (0, 1]"));
        }
        let n = rows * cols;
        let mut map = Self {
            rows,
            cols,
            tiles: vec![Tile::Frozen; n],
        };
        let mut scratch = Vec::with_capacity(n);
        for _ in 0..MAX_GENERATION_ATTEMPTS {
            for t in map.tiles.iter_mut() {
                *t = if rng.random_bool(frozen_prob) {
                    Tile::Frozen
                } else {
                    Tile::Hole
                };
            }
            map.tiles[0] = Tile::Start;
            map.tiles[n - 1] = Tile::Goal;
            scratch.clear();
            scratch.extend((1..n - 1).filter(|&i| map.tiles[i] == Tile::Frozen));
            if scratch.len() < subgoals || !map.has_path_to_goal() {
                continue;
            }
            for j in rand::seq::index::sample(rng, scratch.len(), subgoals) {
                map.tiles[scratch[j]] = Tile::SubGoal;
            }
            return Ok(map);
        }
        Err(MapError::GenerationFailed {
            rows,
            cols,
            subgoals,
            frozen_prob,
            attempts: MAX_GENERATION_ATTEMPTS,
        })
    }

    /// Whether a 4-neighbour path over non-hole tiles joins the start tile to a goal tile
    /// (gymnasium's `is_valid`, here a breadth-first search).
    pub fn has_path_to_goal(&self) -> bool {
        let Some(start) = self.tiles.iter().position(|t| *t == Tile::Start) else {
            return false;
        };
        let mut seen = vec![false; self.tiles.len()];
        let mut queue = VecDeque::with_capacity(self.tiles.len());
        seen[start] = true;
        queue.push_back(start);
        while let Some(i) = queue.pop_front() {
            if self.tiles[i] == Tile::Goal {
                return true;
            }
            let (r, c) = (i / self.cols, i % self.cols);
            let mut visit = |j: usize| {
                if !seen[j] && self.tiles[j] != Tile::Hole {
                    seen[j] = true;
                    queue.push_back(j);
                }
            };
            if r > 0 {
                visit(i - self.cols);
            }
            if r + 1 < self.rows {
                visit(i + self.cols);
            }
            if c > 0 {
                visit(i - 1);
            }
            if c + 1 < self.cols {
                visit(i + 1);
            }
        }
        false
    }

    /// Number of rows (height).
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Number of columns (width).
    pub fn cols(&self) -> usize {
        self.cols
    }

    /// All tiles, row-major: index `row * cols + col`.
    pub fn tiles(&self) -> &[Tile] {
        &self.tiles
    }

    /// The tile at (`row`, `col`), or `None` outside the map.
    pub fn get(&self, row: usize, col: usize) -> Option<Tile> {
        if row < self.rows && col < self.cols {
            Some(self.tiles[row * self.cols + col])
        } else {
            None
        }
    }

    /// Position (`row`, `col`) of the start tile, (0, 0) if the map has none.
    pub fn start(&self) -> (usize, usize) {
        self.tiles
            .iter()
            .position(|t| *t == Tile::Start)
            .map_or((0, 0), |i| (i / self.cols, i % self.cols))
    }

    /// Row-major indices of the frozen tiles (`S` and `F`).
    pub fn frozen_indices(&self) -> Vec<usize> {
        (0..self.tiles.len())
            .filter(|&i| self.tiles[i].is_frozen())
            .collect()
    }

    /// The map as gymnasium-style row strings.
    pub fn to_rows(&self) -> Vec<String> {
        self.tiles
            .chunks(self.cols)
            .map(|row| row.iter().map(|t| t.letter()).collect())
            .collect()
    }
}

impl fmt::Display for LakeMap {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for row in self.to_rows() {
            writeln!(f, "{row}")?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::{Purpose, stream};

    #[test]
    fn parses_and_round_trips() {
        let rows = ["SFFF", "FHUH", "FFFH", "HFFG"];
        let m = LakeMap::parse(&rows).unwrap();
        assert_eq!((m.rows(), m.cols()), (4, 4));
        assert_eq!(m.start(), (0, 0));
        assert_eq!(m.get(1, 2), Some(Tile::SubGoal));
        assert_eq!(m.get(3, 3), Some(Tile::Goal));
        assert_eq!(m.get(4, 0), None);
        assert_eq!(m.to_rows(), rows);
        assert!(m.has_path_to_goal());
        assert_eq!(m.frozen_indices().len(), 10);
    }

    #[test]
    fn rectangular_maps_are_allowed() {
        let m = LakeMap::parse(&["SFH", "FFG"]).unwrap();
        assert_eq!((m.rows(), m.cols()), (2, 3));
    }

    #[test]
    fn parse_errors_name_the_problem() {
        let empty: [&str; 0] = [];
        assert!(matches!(LakeMap::parse(&empty), Err(MapError::Empty)));
        assert!(matches!(LakeMap::parse(&[""]), Err(MapError::Empty)));
        match LakeMap::parse(&["SFF", "FF", "FFG"]) {
            Err(MapError::Ragged { row, len, expected }) => {
                assert_eq!((row, len, expected), (1, 2, 3))
            }
            other => panic!("expected ragged, got {other:?}"),
        }
        match LakeMap::parse(&["SFF", "FXF", "FFG"]) {
            Err(MapError::UnknownTile {
                letter, row, col, ..
            }) => assert_eq!((letter, row, col), ('X', 1, 1)),
            other => panic!("expected unknown tile, got {other:?}"),
        }
        assert!(matches!(
            LakeMap::parse(&["FFF", "FFG"]),
            Err(MapError::NoStart)
        ));
        match LakeMap::parse(&["SFF", "FFS"]) {
            Err(MapError::MultipleStarts {
                first_row,
                first_col,
                row,
                col,
            }) => assert_eq!((first_row, first_col, row, col), (0, 0, 1, 2)),
            other => panic!("expected multiple starts, got {other:?}"),
        }
        let wide = ["S".repeat(65)];
        assert!(matches!(
            LakeMap::parse(&wide),
            Err(MapError::TooLarge { .. })
        ));
        let msg = LakeMap::parse(&["SFF", "FF"]).unwrap_err().to_string();
        assert!(msg.contains("row 1") && msg.contains("2 tiles") && msg.contains("expected 3"));
    }

    #[test]
    fn map_files_parse_and_report_io_errors() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.txt");
        std::fs::write(&path, "SFF\r\nFHF\nFFG\n\n  \n").unwrap();
        let m = LakeMap::from_file(&path).unwrap();
        assert_eq!(m.to_rows(), ["SFF", "FHF", "FFG"]);
        std::fs::write(&path, "SFF\nFHF\nFFGG\n").unwrap();
        assert!(matches!(
            LakeMap::from_file(&path),
            Err(MapError::Ragged { row: 2, .. })
        ));
        let missing = dir.path().join("missing.txt");
        assert!(matches!(
            LakeMap::from_file(&missing),
            Err(MapError::Io { .. })
        ));
    }

    #[test]
    fn generator_guarantees_hold_over_many_seeds() {
        let (size, p, subgoals) = (16, 0.8, 2);
        let mut frozen = 0usize;
        let mut total = 0usize;
        for seed in 0..300 {
            let mut rng = stream(seed, 0, 0, Purpose::Map);
            let m = LakeMap::generate(size, size, p, subgoals, &mut rng).unwrap();
            assert!(m.has_path_to_goal(), "seed {seed}: no path");
            assert_eq!(m.get(0, 0), Some(Tile::Start));
            assert_eq!(m.get(size - 1, size - 1), Some(Tile::Goal));
            let count = |t| m.tiles().iter().filter(|x| **x == t).count();
            assert_eq!(count(Tile::SubGoal), subgoals, "seed {seed}");
            assert_eq!(count(Tile::Start), 1);
            assert_eq!(count(Tile::Goal), 1);
            // Interior tiles (not S, not G): sub-goals were frozen tiles.
            frozen += count(Tile::Frozen) + count(Tile::SubGoal);
            total += size * size - 2;
        }
        // Path conditioning raises the frozen share slightly above p; 300 boards of 254 tiles give
        // a standard error of about 0.0015.
        let share = frozen as f64 / total as f64;
        assert!((share - p).abs() < 0.02, "frozen share {share}");
    }

    #[test]
    fn generator_is_deterministic_and_checks_feasibility() {
        let a = LakeMap::generate(8, 8, 0.8, 3, &mut stream(1, 2, 3, Purpose::Map)).unwrap();
        let b = LakeMap::generate(8, 8, 0.8, 3, &mut stream(1, 2, 3, Purpose::Map)).unwrap();
        let c = LakeMap::generate(8, 8, 0.8, 3, &mut stream(1, 2, 4, Purpose::Map)).unwrap();
        assert_eq!(a, b);
        assert_ne!(a, c);
        let mut rng = stream(0, 0, 0, Purpose::Map);
        assert!(matches!(
            LakeMap::generate(2, 2, 0.8, 3, &mut rng),
            Err(MapError::Infeasible { .. })
        ));
        assert!(matches!(
            LakeMap::generate(1, 1, 0.8, 0, &mut rng),
            Err(MapError::Infeasible { .. })
        ));
        assert!(matches!(
            LakeMap::generate(4, 4, 0.0, 0, &mut rng),
            Err(MapError::Infeasible { .. })
        ));
        // All frozen at p = 1: every interior tile but the sub-goals is F.
        let full = LakeMap::generate(4, 4, 1.0, 14, &mut rng).unwrap();
        assert_eq!(
            full.tiles().iter().filter(|t| **t == Tile::SubGoal).count(),
            14
        );
    }

    #[test]
    fn path_check_sees_blocked_maps() {
        let blocked = LakeMap::parse(&["SFH", "FHF", "HFG"]).unwrap();
        assert!(!blocked.has_path_to_goal());
        let open = LakeMap::parse(&["SFH", "FFF", "HHG"]).unwrap();
        assert!(open.has_path_to_goal());
    }
}
