//! Incremental frontier detection on the robot's grid, in the spirit of
//! WFD-INC / FFD (Quin et al., Front. Robot. AI 8:616470): the set of
//! frontier cells is kept up to date from the cells that changed, since a
//! changed cell can only change the frontier status of itself and its 8
//! neighbours, so that planning never scans the whole grid.
//!
//! A cell is a frontier when it is known and free (occupancy below 65 %),
//! not given up on, and has at least two unknown 8-neighbours.

use alc_core::grid::UNKNOWN;

/// The 8-neighbourhood, in the order the searches visit it.
pub(crate) const NEIGHBOURS: [(i64, i64); 8] = [(1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1)];

/// Occupancy (percent) from which a cell is an obstacle.
const OCCUPIED: u8 = 65;

/// Whether cell `c` of a `width × height` grid of `cells` is a frontier
/// (see the module documentation), computed from scratch.
pub(crate) fn is_frontier(cells: &[u8], abandoned: &[bool], width: usize, height: usize, c: usize) -> bool {
    if cells[c] == UNKNOWN || cells[c] >= OCCUPIED || abandoned[c] {
        return false;
    }
    let (i, j) = ((c % width) as i64, (c / width) as i64);
    let mut unknown = 0;
    for (di, dj) in NEIGHBOURS {
        let (ni, nj) = (i + di, j + dj);
        if ni >= 0 && nj >= 0 && (ni as usize) < width && (nj as usize) < height && cells[nj as usize * width + ni as usize] == UNKNOWN {
            unknown += 1;
        }
    }
    unknown >= 2
}

/// Not in the list.
const ABSENT: u32 = u32::MAX;

/// The frontier cells of a grid, kept up to date from changed cells.
#[derive(Clone, Debug)]
pub(crate) struct Frontiers {
    width: usize,
    height: usize,
    /// Position of each cell in `list`, [`ABSENT`] when it is no frontier.
    pos: Vec<u32>,
    /// The frontier cells, in no particular order.
    list: Vec<usize>,
    /// Visit marks of the grouping search: `mark[c] == round` if visited.
    mark: Vec<u32>,
    round: u32,
}

impl Frontiers {
    /// No frontier on a `width × height` grid (as on an unknown grid).
    pub(crate) fn new(width: usize, height: usize) -> Self {
        let n = width * height;
        Self { width, height, pos: vec![ABSENT; n], list: Vec::new(), mark: vec![0; n], round: 0 }
    }

    /// Whether cell `c` is a frontier.
    #[inline]
    pub(crate) fn contains(&self, c: usize) -> bool {
        self.pos[c] != ABSENT
    }

    /// The frontier cells, in no particular order.
    #[cfg(test)]
    pub(crate) fn cells(&self) -> &[usize] {
        &self.list
    }

    fn set(&mut self, c: usize, frontier: bool) {
        match (self.pos[c] != ABSENT, frontier) {
            (false, true) => {
                self.pos[c] = self.list.len() as u32;
                self.list.push(c);
            }
            (true, false) => {
                let at = self.pos[c] as usize;
                self.list.swap_remove(at);
                if let Some(&moved) = self.list.get(at) {
                    self.pos[moved] = at as u32;
                }
                self.pos[c] = ABSENT;
            }
            _ => {}
        }
    }

    /// Brings the set up to date after `changed` cells changed value in
    /// `cells` or in `abandoned`: each and its 8 neighbours are judged
    /// again.
    pub(crate) fn update(&mut self, cells: &[u8], abandoned: &[bool], changed: impl IntoIterator<Item = usize>) {
        let (w, h) = (self.width, self.height);
        for c in changed {
            let (i, j) = ((c % w) as i64, (c / w) as i64);
            for (di, dj) in [(0, 0)].into_iter().chain(NEIGHBOURS) {
                let (ni, nj) = (i + di, j + dj);
                if ni >= 0 && nj >= 0 && (ni as usize) < w && (nj as usize) < h {
                    let n = nj as usize * w + ni as usize;
                    self.set(n, is_frontier(cells, abandoned, w, h, n));
                }
            }
        }
    }

    /// The cells of the frontiers (8-connected groups of frontier cells)
    /// of at least `min_cells` cells, in no particular order.
    pub(crate) fn groups(&mut self, min_cells: usize) -> Vec<usize> {
        self.round = self.round.wrapping_add(1);
        if self.round == 0 {
            self.mark.fill(0);
            self.round = 1;
        }
        let (w, h, round) = (self.width, self.height, self.round);
        let mut kept = Vec::new();
        let mut group = Vec::new();
        for &c in &self.list {
            if self.mark[c] == round {
                continue;
            }
            self.mark[c] = round;
            group.clear();
            group.push(c);
            let mut k = 0;
            while k < group.len() {
                let (i, j) = ((group[k] % w) as i64, (group[k] / w) as i64);
                k += 1;
                for (di, dj) in NEIGHBOURS {
                    let (ni, nj) = (i + di, j + dj);
                    if ni < 0 || nj < 0 || ni as usize >= w || nj as usize >= h {
                        continue;
                    }
                    let n = nj as usize * w + ni as usize;
                    if self.mark[n] != round && self.pos[n] != ABSENT {
                        self.mark[n] = round;
                        group.push(n);
                    }
                }
            }
            if group.len() >= min_cells {
                kept.extend_from_slice(&group);
            }
        }
        kept
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mapping::GridMapper;
    use crate::sensor::DepthSensor;
    use alc_formats::ros_map::read_ros_map;
    use nalgebra::{Isometry2, Vector2};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    const DEPOT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../data/maps/depot.yaml");

    /// The frontier cells by a scan of the whole grid, sorted.
    fn full_scan(cells: &[u8], abandoned: &[bool], w: usize, h: usize) -> Vec<usize> {
        (0..w * h).filter(|&c| is_frontier(cells, abandoned, w, h, c)).collect()
    }

    /// The kept groups by the whole-grid scan the simulation used to do.
    fn full_groups(cells: &[u8], abandoned: &[bool], w: usize, h: usize, min_cells: usize) -> Vec<usize> {
        let f = |c: usize| is_frontier(cells, abandoned, w, h, c);
        let mut visited = vec![false; w * h];
        let mut kept = Vec::new();
        for c in 0..w * h {
            if visited[c] || !f(c) {
                continue;
            }
            visited[c] = true;
            let mut group = vec![c];
            let mut k = 0;
            while k < group.len() {
                let (i, j) = ((group[k] % w) as i64, (group[k] / w) as i64);
                k += 1;
                for (di, dj) in NEIGHBOURS {
                    let (ni, nj) = (i + di, j + dj);
                    if ni >= 0 && nj >= 0 && (ni as usize) < w && (nj as usize) < h {
                        let n = nj as usize * w + ni as usize;
                        if !visited[n] && f(n) {
                            visited[n] = true;
                            group.push(n);
                        }
                    }
                }
            }
            if group.len() >= min_cells {
                kept.extend(group);
            }
        }
        kept.sort_unstable();
        kept
    }

    fn sorted(mut v: Vec<usize>) -> Vec<usize> {
        v.sort_unstable();
        v
    }

    #[test]
    fn incremental_frontiers_equal_a_full_scan() {
        let truth = read_ros_map(std::path::Path::new(DEPOT)).unwrap();
        let sensor = DepthSensor::default();
        let (w, h) = (truth.width, truth.height);
        for seed in 0..3u64 {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let mut mapper = GridMapper::new(&truth);
            let mut frontiers = Frontiers::new(w, h);
            let mut abandoned = vec![false; w * h];
            let mut kfs = Vec::new();
            let mut checked_nonempty = 0;
            for step in 0..60 {
                let idx = loop {
                    let idx = rng.random_range(0..truth.cells.len());
                    if truth.cells[idx] == 0 {
                        break idx;
                    }
                };
                let c = truth.cell_centre(idx);
                let p = Isometry2::new(Vector2::new(c.x, c.y), rng.random_range(-3.0..3.0));
                let scan = sensor.scan(&truth, &p);
                mapper.integrate(&p, &scan);
                kfs.push((p, scan));
                let mut changed = mapper.take_changed();
                if step % 7 == 3 {
                    // Give up a square of cells.
                    let (ci, cj) = (rng.random_range(0..w), rng.random_range(0..h));
                    for j in cj.saturating_sub(5)..(cj + 5).min(h) {
                        for i in ci.saturating_sub(5)..(ci + 5).min(w) {
                            abandoned[j * w + i] = true;
                            changed.push(j * w + i);
                        }
                    }
                }
                if step % 10 == 9 {
                    // A re-render: every pose moved a little.
                    let moved: Vec<Isometry2<f64>> = kfs
                        .iter()
                        .map(|(p, _)| Isometry2::new(Vector2::new(p.translation.x + rng.random_range(-0.2..0.2), p.translation.y), p.rotation.angle() + 0.01))
                        .collect();
                    mapper.rerender(kfs.iter().zip(&moved).map(|((p, s), q)| (p, q, s)));
                    for (k, q) in moved.into_iter().enumerate() {
                        kfs[k].0 = q;
                    }
                    changed.extend(mapper.take_changed());
                }
                frontiers.update(mapper.cells(), &abandoned, changed);
                let expected = full_scan(mapper.cells(), &abandoned, w, h);
                assert_eq!(sorted(frontiers.cells().to_vec()), expected, "seed {seed}, step {step}");
                for &c in &expected {
                    assert!(frontiers.contains(c));
                }
                for min_cells in [1, 5, 20] {
                    let groups = sorted(frontiers.groups(min_cells));
                    assert_eq!(groups, full_groups(mapper.cells(), &abandoned, w, h, min_cells), "seed {seed}, step {step}");
                }
                checked_nonempty += usize::from(!expected.is_empty());
            }
            assert!(checked_nonempty > 50);
        }
    }
}
