//! The ground under the logs: a robust plane fit (RANSAC with an up prior, then least squares on
//! the inliers) to points that no mask covers, per frame and per log neighbourhood.
//!
//! The fused method uses it twice: to drop mask pixels whose points lie on the ground (boundary
//! noise, the road) and to reject detections that are flat (a road or ground patch segmented as a
//! log, the paper's worst errors); and as the contact prior of a log resting on the ground.

use nalgebra::{Matrix3, Point3, SymmetricEigen, Vector3};

use crate::sim::geometry::mix64;

/// A plane `normal · p = offset_m`, normal pointing up.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GroundPlane {
    /// Unit normal with `z > 0` (world frame).
    pub normal: Vector3<f64>,
    pub offset_m: f64,
    /// Points within [`GroundConfig::inlier_m`] of the plane.
    pub inliers: usize,
}

impl GroundPlane {
    /// Signed height of `p` above the plane (m).
    pub fn height_m(&self, p: &Point3<f64>) -> f64 {
        self.normal.dot(&p.coords) - self.offset_m
    }
}

/// Ground fit parameters.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GroundConfig {
    /// Largest distance of an inlier from the plane (m): about 2 sigma of the stereo noise at 5 m.
    pub inlier_m: f64,
    /// Largest angle between the plane's normal and world up (rad); standing trunks and log
    /// sides are steeper and never become the ground.
    pub max_tilt_rad: f64,
    /// RANSAC hypotheses.
    pub iterations: usize,
    /// Fewest points (and inliers) for a fit.
    pub min_points: usize,
    /// Smallest share of the points that must be inliers.
    pub min_inlier_fraction: f64,
}

impl Default for GroundConfig {
    fn default() -> Self {
        Self {
            inlier_m: 0.05,
            max_tilt_rad: 0.35,
            iterations: 48,
            min_points: 30,
            min_inlier_fraction: 0.3,
        }
    }
}

/// A small deterministic generator (splitmix64) for the RANSAC draws.
#[derive(Clone, Copy, Debug)]
pub(crate) struct SplitMix(pub(crate) u64);

impl SplitMix {
    pub(crate) fn next_u64(&mut self) -> u64 {
        let out = mix64(self.0);
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        out
    }

    /// Uniform in `0..n` (`n > 0`).
    pub(crate) fn below(&mut self, n: usize) -> usize {
        ((self.next_u64() >> 11) as f64 / (1u64 << 53) as f64 * n as f64) as usize % n.max(1)
    }
}

/// The dominant near-horizontal plane of `points`, or `None` when there are too few points or
/// no plane holds enough of them. Deterministic for a given `seed`.
pub fn fit_plane(points: &[Point3<f64>], config: &GroundConfig, seed: u64) -> Option<GroundPlane> {
    let n = points.len();
    if n < config.min_points.max(3) {
        return None;
    }
    let min_up = config.max_tilt_rad.cos();
    let mut rng = SplitMix(seed ^ 0x6A09_E667_F3BC_C908);
    let count_in = |set: &[Point3<f64>], normal: &Vector3<f64>, offset: f64| {
        set.iter()
            .filter(|p| (normal.dot(&p.coords) - offset).abs() < config.inlier_m)
            .count()
    };
    let count = |normal: &Vector3<f64>, offset: f64| count_in(points, normal, offset);
    // Hypotheses are scored on an even subsample (at most 400 points): the ranking needs no more.
    let step = n.div_ceil(400).max(1);
    let scoring: Vec<Point3<f64>> = points.iter().step_by(step).copied().collect();
    let mut best: Option<(Vector3<f64>, f64, usize)> = None;
    for _ in 0..config.iterations {
        let (i, j, k) = (rng.below(n), rng.below(n), rng.below(n));
        if i == j || j == k || i == k {
            continue;
        }
        let (a, b, c) = (points[i], points[j], points[k]);
        let Some(mut normal) = (b - a).cross(&(c - a)).try_normalize(1e-9) else {
            continue;
        };
        if normal.z < 0.0 {
            normal = -normal;
        }
        if normal.z < min_up {
            continue;
        }
        let offset = normal.dot(&a.coords);
        let inliers = count_in(&scoring, &normal, offset);
        if best.is_none_or(|(_, _, b)| inliers > b) {
            best = Some((normal, offset, inliers));
        }
    }
    let (normal, offset, _) = best?;
    // Least squares on the inliers: the covariance's smallest eigenvector.
    let inliers: Vec<&Point3<f64>> = points
        .iter()
        .filter(|p| (normal.dot(&p.coords) - offset).abs() < config.inlier_m)
        .collect();
    let m = inliers.len() as f64;
    let centroid = inliers
        .iter()
        .fold(Vector3::zeros(), |acc, p| acc + p.coords)
        / m;
    let mut cov = Matrix3::zeros();
    for p in &inliers {
        let d = p.coords - centroid;
        cov += d * d.transpose();
    }
    let eigen = SymmetricEigen::new(cov / m);
    let smallest = eigen.eigenvalues.imin();
    let mut refined = eigen.eigenvectors.column(smallest).into_owned();
    if refined.z < 0.0 {
        refined = -refined;
    }
    let (normal, offset) = if refined.z >= min_up && refined.iter().all(|v| v.is_finite()) {
        (refined, refined.dot(&centroid))
    } else {
        (normal, offset)
    };
    let inliers = count(&normal, offset);
    let enough = inliers >= config.min_points
        && inliers as f64 >= config.min_inlier_fraction * n as f64
        && offset.is_finite();
    enough.then_some(GroundPlane {
        normal,
        offset_m: offset,
        inliers,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_a_tilted_ground_among_clutter() {
        let mut rng = SplitMix(7);
        let mut unit = || (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
        let mut points = Vec::new();
        // Ground z = 0.05 x + 0.3 with +-2 cm noise, 300 points.
        for _ in 0..300 {
            let (x, y) = (unit() * 10.0, unit() * 10.0 - 5.0);
            points.push(Point3::new(x, y, 0.05 * x + 0.3 + (unit() - 0.5) * 0.04));
        }
        // A standing trunk (vertical) and a log top 0.3 m up: 150 points of clutter.
        for _ in 0..100 {
            points.push(Point3::new(4.0, 1.0, unit() * 5.0));
        }
        for _ in 0..50 {
            let x = unit() * 4.0;
            points.push(Point3::new(x, 2.0 + unit() * 0.1, 0.05 * x + 0.6));
        }
        let plane = fit_plane(&points, &GroundConfig::default(), 1).expect("plane");
        let want = Vector3::new(-0.05, 0.0, 1.0).normalize();
        assert!((plane.normal - want).norm() < 0.01, "{:?}", plane.normal);
        assert!((plane.height_m(&Point3::new(2.0, 0.0, 0.4))).abs() < 0.01);
        assert!(plane.inliers >= 290 && plane.inliers < 330);
    }

    #[test]
    fn no_plane_from_too_few_or_only_steep_points() {
        let config = GroundConfig::default();
        assert!(fit_plane(&[Point3::origin(); 5], &config, 0).is_none());
        let wall: Vec<Point3<f64>> = (0..200)
            .map(|i| Point3::new(1.0, f64::from(i % 20) * 0.1, f64::from(i / 20) * 0.1))
            .collect();
        assert!(fit_plane(&wall, &config, 0).is_none());
    }
}
