//! A truncated cone fitted to a log's surface points: robust Gauss-Newton (iteratively
//! reweighted, Cauchy weights on a MAD scale) started from PCA, with weak priors on the radius
//! and the taper and, for a log resting on the ground, a contact prior (axis height above the
//! ground = radius).
//!
//! Model: axis point `c`, unit axis `d`, radius `r(s) = r0 + k s` at `s = (p - c) · d`. A point's
//! residual is its distance from the axis minus `r(s)`. Parameters are updated in a local frame
//! (`e1`, `e2` perpendicular to `d`): `c += b1 e1 + b2 e2`, `d <- normalise(d + a1 e1 + a2 e2)`,
//! `r0`, `k`, so there are six unknowns and no gauge freedom. The Jacobian is analytic.
//!
//! One-sided views (only the side facing the camera is seen) leave radius and axis depth
//! coupled; the priors and the fusion of views from several positions (`super::fused`) break the
//! coupling. The fit reports its parameter covariance, from which the caller derives the grip
//! point's uncertainty.

use nalgebra::{Matrix6, Point3, Unit, Vector3, Vector6};

use super::ground::GroundPlane;

/// Points per independent observation of the surface, for the covariance: neighbouring
/// points share their frame's correlated stereo noise (calibrated on the simulator, see
/// docs/evaluation.md).
const COVARIANCE_INFLATION: f64 = 16.0;

/// A fit has converged once its step is shorter than this many of its standard deviations.
const CONVERGED_STEP_SIGMAS: f64 = 0.05;

/// A fit whose radius grows past this many times the largest radius is given up at once.
const DIVERGED_RADIUS_FACTOR: f64 = 1.5;

/// One surface point and its weight (e.g. how many observations a fused voxel holds).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FitPoint {
    pub point: Point3<f64>,
    pub weight: f64,
}

/// Cone fit parameters; the priors describe 4 m Japanese cedar logs (METHOD.md) loosely.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ConeFitConfig {
    pub max_iterations: usize,
    pub min_points: usize,
    /// Radius prior (mean, sigma; m): weak, it only steers a one-sided view.
    pub radius_prior_m: f64,
    pub radius_prior_sigma_m: f64,
    /// Taper prior: mean and sigma (radius change per metre of axis).
    pub taper_prior: f64,
    pub taper_prior_sigma: f64,
    /// Contact prior: sigma (m) of `height(axis) - radius` at both ends of a log on the ground.
    pub ground_contact_sigma_m: f64,
    /// The contact prior is used only when a free fit puts the axis within this distance of
    /// "resting on the ground" (logs on other logs are not pulled down) and, given a radius
    /// measured apart from the fit ([`ShapePriors::radius_m`]), its top within this distance
    /// plus 4 of that radius's sigmas of two such radii.
    pub ground_contact_max_gap_m: f64,
    /// A fit outside these radii is a failure.
    pub min_radius_m: f64,
    pub max_radius_m: f64,
}

impl Default for ConeFitConfig {
    fn default() -> Self {
        Self {
            max_iterations: 15,
            min_points: 30,
            radius_prior_m: 0.14,
            radius_prior_sigma_m: 0.08,
            taper_prior: 0.0,
            taper_prior_sigma: 0.01,
            ground_contact_sigma_m: 0.02,
            ground_contact_max_gap_m: 0.1,
            min_radius_m: 0.03,
            max_radius_m: 0.6,
        }
    }
}

/// Why a cone could not be fitted.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum ConeFitError {
    #[error("{got} points, at least {need} needed")]
    TooFewPoints { got: usize, need: usize },
    #[error("the points have no dominant direction")]
    Degenerate,
    #[error("the fit did not converge to a log-sized cone")]
    Diverged,
}

/// A fitted cone.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ConeFit {
    pub point_on_axis: Point3<f64>,
    pub axis: Unit<Vector3<f64>>,
    /// Radius at `point_on_axis` (m).
    pub radius_m: f64,
    /// Radius change per metre along `axis`.
    pub taper: f64,
    /// Extent of the inlier points along the axis, `s` from `point_on_axis` (m), robust (0.5 and
    /// 99.5 percentiles).
    pub s_range_m: [f64; 2],
    /// Robust residual scale (m).
    pub residual_sigma_m: f64,
    /// Whether the ground contact prior was used.
    pub ground_contact: bool,
    /// Covariance of `[b1, b2, a1, a2, r0, k]` in the local frame `basis` at the solution.
    pub covariance: Matrix6<f64>,
    pub basis: [Vector3<f64>; 2],
}

impl ConeFit {
    /// A fit along x through `point_on_axis`, 4 m long (`s` from -2 to 2 m), with a tight
    /// covariance: a fixture for the tests of what is made of a fit.
    #[cfg(test)]
    pub(crate) fn along_x(point_on_axis: Point3<f64>, radius_m: f64, taper: f64) -> Self {
        Self {
            point_on_axis,
            axis: Vector3::x_axis(),
            radius_m,
            taper,
            s_range_m: [-2.0, 2.0],
            residual_sigma_m: 0.02,
            ground_contact: false,
            covariance: Matrix6::identity() * 1e-6,
            basis: [Vector3::y(), Vector3::z()],
        }
    }

    /// Standard deviation of `taper` from the fit's covariance (per metre).
    pub fn taper_sigma(&self) -> f64 {
        self.covariance[(5, 5)].max(0.0).sqrt()
    }

    pub fn radius_at_m(&self, s_m: f64) -> f64 {
        self.radius_m + self.taper * s_m
    }

    pub fn axis_point(&self, s_m: f64) -> Point3<f64> {
        self.point_on_axis + self.axis.into_inner() * s_m
    }

    /// `s` of `p` along the axis.
    pub fn s_of(&self, p: &Point3<f64>) -> f64 {
        (p - self.point_on_axis).dot(&self.axis)
    }

    /// Distance of `p` from the surface (positive outside).
    pub fn residual_m(&self, p: &Point3<f64>) -> f64 {
        residual(
            &self.point_on_axis,
            &self.axis,
            self.radius_m,
            self.taper,
            p,
        )
    }

    /// The cone moved by the parameter step `delta = [b1, b2, a1, a2, r0, k]` in its basis.
    pub fn perturbed(&self, delta: &Vector6<f64>) -> (Point3<f64>, Vector3<f64>, f64, f64) {
        let [e1, e2] = self.basis;
        let c = self.point_on_axis + e1 * delta[0] + e2 * delta[1];
        let d = (self.axis.into_inner() + e1 * delta[2] + e2 * delta[3]).normalize();
        (c, d, self.radius_m + delta[4], self.taper + delta[5])
    }
}

fn residual(c: &Point3<f64>, d: &Vector3<f64>, r0: f64, k: f64, p: &Point3<f64>) -> f64 {
    let w = p - c;
    let s = w.dot(d);
    (w - d * s).norm() - (r0 + k * s)
}

/// Two unit vectors perpendicular to `d` and to each other.
pub fn perpendicular_basis(d: &Vector3<f64>) -> [Vector3<f64>; 2] {
    let helper = if d.z.abs() < 0.9 {
        Vector3::z()
    } else {
        Vector3::x()
    };
    let e1 = d.cross(&helper).normalize();
    [e1, d.cross(&e1)]
}

/// Fits a cone to `points`, free of the ground. `towards_points` is a direction from where the
/// points were seen towards them (the axis lies beyond the visible surface). The ground
/// contact prior: [`fit_cone_with`].
pub fn fit_cone(
    points: &[FitPoint],
    towards_points: &Vector3<f64>,
    config: &ConeFitConfig,
) -> Result<ConeFit, ConeFitError> {
    fit_cone_with(
        points,
        None,
        towards_points,
        None,
        ShapePriors::default(),
        config,
    )
}

/// Priors measured apart from the surface fit, each replacing the config's weak one when given:
/// the radius at the middle of the points (e.g. from the silhouette's width) and the taper
/// (radius change per metre along the axis), each as (mean, sigma).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ShapePriors {
    pub radius_m: Option<(f64, f64)>,
    pub taper: Option<(f64, f64)>,
}

/// [`fit_cone`] started from an earlier fit of the same log (`start`, which saves most of the
/// iterations when the points changed little: a log fused over frames), with measured `priors`.
pub fn fit_cone_with(
    points: &[FitPoint],
    start: Option<&ConeFit>,
    towards_points: &Vector3<f64>,
    ground: Option<&GroundPlane>,
    priors: ShapePriors,
    config: &ConeFitConfig,
) -> Result<ConeFit, ConeFitError> {
    let mut config = *config;
    // A radius measured apart from the fit: the radius prior, and a check of ground contact.
    let measured_radius = priors
        .radius_m
        .filter(|(radius, sigma)| radius.is_finite() && *sigma > 0.0);
    if let Some((radius, sigma)) = measured_radius {
        config.radius_prior_m = radius;
        config.radius_prior_sigma_m = sigma;
    }
    if let Some((taper, sigma)) = priors.taper
        && taper.is_finite()
        && sigma > 0.0
    {
        config.taper_prior = taper;
        config.taper_prior_sigma = sigma;
    }
    let config = &config;
    let usable: Vec<FitPoint> = points
        .iter()
        .copied()
        .filter(|p| p.weight > 0.0 && p.point.coords.iter().all(|v| v.is_finite()))
        .collect();
    if usable.len() < config.min_points.max(8) {
        return Err(ConeFitError::TooFewPoints {
            got: usable.len(),
            need: config.min_points.max(8),
        });
    }
    if let Some(start) = start {
        let state = State {
            c: start.point_on_axis,
            d: start.axis.into_inner(),
            r0: start.radius_m,
            k: start.taper,
        };
        let with_ground = if start.ground_contact { ground } else { None };
        let (_, fit) = iterate(&usable, state, with_ground, config)?;
        // Still resting on the ground (or still not)?
        let keep = match ground {
            Some(plane) => {
                fit.ground_contact == contact_plausible(&fit, plane, measured_radius, config)
            }
            None => !fit.ground_contact,
        };
        if keep {
            return Ok(fit);
        }
    }
    // PCA start.
    let total_w: f64 = usable.iter().map(|p| p.weight).sum();
    let mean = usable
        .iter()
        .fold(Vector3::zeros(), |acc, p| acc + p.point.coords * p.weight)
        / total_w;
    let mut cov = nalgebra::Matrix3::zeros();
    for p in &usable {
        let v = p.point.coords - mean;
        cov += v * v.transpose() * p.weight;
    }
    let eigen = nalgebra::SymmetricEigen::try_new(cov / total_w, 1e-12, 100)
        .ok_or(ConeFitError::Degenerate)?;
    let major = eigen.eigenvalues.imax();
    if eigen.eigenvalues[major].is_nan() || eigen.eigenvalues[major] <= 1e-6 {
        return Err(ConeFitError::Degenerate);
    }
    let d0 = eigen.eigenvectors.column(major).into_owned().normalize();
    let side = towards_points - d0 * towards_points.dot(&d0);
    let side = side
        .try_normalize(1e-9)
        .unwrap_or_else(|| -perpendicular_basis(&d0)[1]);
    let r_init = config.radius_prior_m;
    let initial = State {
        c: Point3::from(mean) + side * (0.7 * r_init),
        d: d0,
        r0: r_init,
        k: 0.0,
    };
    let (state, free) = iterate(&usable, initial, None, config)?;
    match ground {
        Some(plane) if contact_plausible(&free, plane, measured_radius, config) => {
            Ok(iterate(&usable, state, Some(plane), config)?.1)
        }
        _ => Ok(free),
    }
}

/// Whether `fit` rests on `plane`. With a radius measured apart from the fit
/// (`measured_radius`: mean, sigma; the silhouette's), its top, which the points show, about
/// two of those radii up. Without one (a new track's first fits), the axis at the middle of the
/// log about the fit's own radius up, which a one-sided fit of a log on others can pass
/// (below): the caller must not trust that contact for the grip's uncertainty (the fused
/// method does not).
///
/// A one-sided fit trades radius for axis depth, keeping the visible surface where it is, so
/// its axis height says little: a log on top of others, fitted with twice its radius, has its
/// axis about one (wrong) radius above the ground, and a log on the ground fitted the same way
/// has its axis near the ground. Their tops tell them apart.
fn contact_plausible(
    fit: &ConeFit,
    plane: &GroundPlane,
    measured_radius: Option<(f64, f64)>,
    config: &ConeFitConfig,
) -> bool {
    let mid = 0.5 * (fit.s_range_m[0] + fit.s_range_m[1]);
    let axis_height = plane.height_m(&fit.axis_point(mid));
    let radius = fit.radius_at_m(mid);
    match measured_radius {
        Some((measured, sigma)) => {
            let top = axis_height + radius;
            (top - 2.0 * measured).abs() < config.ground_contact_max_gap_m + 2.0 * sigma
        }
        None => (axis_height - radius).abs() < config.ground_contact_max_gap_m,
    }
}

#[derive(Clone, Copy, Debug)]
struct State {
    c: Point3<f64>,
    d: Vector3<f64>,
    r0: f64,
    k: f64,
}

// One Gauss-Newton loop: residuals, weights, normal equations and priors share its state.
#[allow(clippy::too_many_lines)]
fn iterate(
    points: &[FitPoint],
    mut state: State,
    ground: Option<&GroundPlane>,
    config: &ConeFitConfig,
) -> Result<(State, ConeFit), ConeFitError> {
    let mut scratch: Vec<f64> = Vec::with_capacity(points.len());
    let mut along: Vec<(f64, f64, f64)> = Vec::with_capacity(points.len());
    let mut sigma = 0.05;
    let mut hessian = Matrix6::zeros();
    let mut basis = perpendicular_basis(&state.d);
    for iteration in 0..config.max_iterations.max(1) {
        basis = perpendicular_basis(&state.d);
        let [e1, e2] = basis;
        // Each point's position along the axis, distance from it and residual, once.
        scratch.clear();
        along.clear();
        for p in points {
            let w = p.point - state.c;
            let s = w.dot(&state.d);
            let rho = (w - state.d * s).norm();
            let r = rho - (state.r0 + state.k * s);
            scratch.push(r.abs());
            along.push((s, rho, r));
        }
        sigma = (1.4826 * median(&mut scratch)).clamp(0.003, 0.2);
        // The upper triangles of the normal matrix and of the information for the covariance
        // (one unit per point: a fused voxel's observations are not independent, the stereo
        // noise is correlated within a frame), row by row, in plain arrays the compiler keeps
        // in registers.
        let mut h_upper = [0.0; 21];
        let mut h_cov_upper = [0.0; 21];
        let mut g_sum = [0.0; 6];
        let s_mid = {
            scratch.clear();
            scratch.extend(along.iter().map(|&(s, _, _)| s));
            median(&mut scratch)
        };
        let (mut s_lo, mut s_hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for (p, &(s, rho, r)) in points.iter().zip(&along) {
            if rho < 1e-9 {
                continue;
            }
            let w = p.point - state.c;
            let n = (w - state.d * s) / rho;
            let cauchy = 1.0 / (1.0 + (r / (2.5 * sigma)).powi(2));
            let weight = p.weight * cauchy;
            if r.abs() < 3.0 * sigma {
                s_lo = s_lo.min(s);
                s_hi = s_hi.max(s);
            }
            let j = [
                -n.dot(&e1),
                -n.dot(&e2),
                -s * n.dot(&e1) - state.k * w.dot(&e1),
                -s * n.dot(&e2) - state.k * w.dot(&e2),
                -1.0,
                -s,
            ];
            let mut at = 0;
            for a in 0..6 {
                for b in a..6 {
                    let jj = j[a] * j[b];
                    h_upper[at] += jj * weight;
                    h_cov_upper[at] += jj * cauchy;
                    at += 1;
                }
            }
            let rw = r * weight;
            for (sum, ja) in g_sum.iter_mut().zip(j) {
                *sum += ja * rw;
            }
        }
        // Both matrices are symmetric: mirrored from their upper triangles.
        let mut h = Matrix6::zeros();
        let mut h_cov = Matrix6::zeros();
        let mut at = 0;
        for a in 0..6 {
            for b in a..6 {
                h[(a, b)] = h_upper[at];
                h[(b, a)] = h_upper[at];
                h_cov[(a, b)] = h_cov_upper[at];
                h_cov[(b, a)] = h_cov_upper[at];
                at += 1;
            }
        }
        let mut g = Vector6::from(g_sum);
        // The data's weight is in units of 1/sigma^2 once divided by the residual variance; the
        // priors are added in the same units.
        let data_scale = 1.0 / (sigma * sigma);
        h *= data_scale;
        g *= data_scale;
        h_cov *= data_scale / COVARIANCE_INFLATION;
        let mut prior = |j: Vector6<f64>, r: f64, prior_sigma: f64| {
            let inv = 1.0 / (prior_sigma * prior_sigma);
            h += j * j.transpose() * inv;
            h_cov += j * j.transpose() * inv;
            g += j * (r * inv);
        };
        prior(
            Vector6::new(0.0, 0.0, 0.0, 0.0, 1.0, s_mid),
            state.r0 + state.k * s_mid - config.radius_prior_m,
            config.radius_prior_sigma_m,
        );
        prior(
            Vector6::new(0.0, 0.0, 0.0, 0.0, 0.0, 1.0),
            state.k - config.taper_prior,
            config.taper_prior_sigma,
        );
        if let Some(plane) = ground
            && s_lo.is_finite()
        {
            let nrm = plane.normal;
            for s in [s_lo, s_hi] {
                let axis_point = state.c + state.d * s;
                let r = plane.height_m(&axis_point) - (state.r0 + state.k * s);
                let j = Vector6::new(
                    nrm.dot(&e1),
                    nrm.dot(&e2),
                    s * nrm.dot(&e1),
                    s * nrm.dot(&e2),
                    -1.0,
                    -s,
                );
                prior(j, r, config.ground_contact_sigma_m);
            }
        }
        hessian = h_cov;
        let damped = h + Matrix6::from_diagonal(&(h.diagonal() * 1e-3));
        let Some(step) = damped.cholesky().map(|c| -c.solve(&g)) else {
            return Err(ConeFitError::Diverged);
        };
        if !step.iter().all(|v| v.is_finite()) {
            return Err(ConeFitError::Diverged);
        }
        state.c += e1 * step[0] + e2 * step[1];
        state.d = (state.d + e1 * step[2] + e2 * step[3]).normalize();
        state.r0 += step[4];
        state.k += step[5];
        // Keep the axis point near the middle of the points (s_mid -> 0): r0 follows.
        let shift = s_mid;
        state.c += state.d * shift;
        state.r0 += state.k * shift;
        // Points flatter than any log (the tops of two logs side by side, a patch of a wide
        // face) send the radius growing, iteration after iteration, to fail the range check
        // below: stop as soon as it is well past the largest radius. (Counted on the simulated
        // dense pile with the trained model's masks: no fit that passed went above the largest
        // radius on the way; see docs/evaluation.md.)
        if state.r0 > DIVERGED_RADIUS_FACTOR * config.max_radius_m {
            return Err(ConeFitError::Diverged);
        }
        // Converged: the step is a small part of the fit's own uncertainty (its length in the
        // reported covariance's standard deviations), or the axis moved less than 0.1 mm and
        // turned less than 0.01 mrad. (The reweighting makes the last steps shrink slowly, by
        // about a quarter an iteration, long after they stopped mattering.)
        let in_sigmas = step.dot(&(h_cov * step)).sqrt();
        let small = in_sigmas < CONVERGED_STEP_SIGMAS
            || (step.fixed_rows::<2>(0).norm() < 1e-4
                && step.fixed_rows::<2>(2).norm() < 1e-5
                && step[4].abs() < 1e-4);
        if small && iteration > 1 {
            break;
        }
    }
    // Final residuals and extent.
    let mut s_in: Vec<f64> = Vec::with_capacity(points.len());
    for p in points {
        let r = residual(&state.c, &state.d, state.r0, state.k, &p.point);
        if r.abs() < 3.0 * sigma {
            s_in.push((p.point - state.c).dot(&state.d));
        }
    }
    let inliers = s_in.len();
    if inliers < config.min_points.max(8) {
        return Err(ConeFitError::Diverged);
    }
    let s_range_m = super::quantiles(&mut s_in, [0.005, 0.995]);
    let radius_ok = [s_range_m[0], s_range_m[1]].iter().all(|&s| {
        let r = state.r0 + state.k * s;
        (config.min_radius_m..=config.max_radius_m).contains(&r)
    });
    let finite = state.c.coords.iter().all(|v| v.is_finite())
        && state.d.iter().all(|v| v.is_finite())
        && state.r0.is_finite()
        && state.k.is_finite();
    if !(radius_ok && finite) {
        return Err(ConeFitError::Diverged);
    }
    let covariance = hessian.try_inverse().ok_or(ConeFitError::Diverged)?;
    let fit = ConeFit {
        point_on_axis: state.c,
        axis: Unit::new_normalize(state.d),
        radius_m: state.r0,
        taper: state.k,
        s_range_m,
        residual_sigma_m: sigma,
        ground_contact: ground.is_some(),
        covariance,
        basis,
    };
    Ok((state, fit))
}

/// Median of `values` (reorders them); 0 for none.
fn median(values: &mut [f64]) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    let mid = values.len() / 2;
    let (_, m, _) = values.select_nth_unstable_by(mid, f64::total_cmp);
    *m
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grip::ground::SplitMix;

    /// Points on the camera-facing half of a tapered log (the side towards -y), with noise.
    fn one_sided_log(noise_m: f64, seed: u64) -> (Vec<FitPoint>, Point3<f64>, Vector3<f64>) {
        let mut rng = SplitMix(seed);
        let mut unit = || (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
        let axis = Vector3::new(1.0, 0.1, 0.0).normalize();
        let small_end = Point3::new(0.0, 5.0, 0.12);
        let (r_small, taper, length) = (0.12, 0.01, 4.0);
        let mut points = Vec::new();
        for _ in 0..1500 {
            let s = unit() * length;
            // Angles facing -y and up: a camera at y < 0 and above sees about 140 degrees.
            let theta = (unit() - 0.5) * 2.4;
            let toward = Vector3::new(0.0, -0.6, 0.8).normalize();
            let toward = (toward - axis * toward.dot(&axis)).normalize();
            let other = axis.cross(&toward);
            let radial = toward * theta.cos() + other * theta.sin();
            let r = r_small + taper * s + (unit() - 0.5) * 2.0 * noise_m;
            points.push(FitPoint {
                point: small_end + axis * s + radial * r,
                weight: 1.0,
            });
        }
        (points, small_end, axis)
    }

    #[test]
    fn a_one_sided_log_gives_its_axis_radii_and_length() {
        let (points, small_end, axis) = one_sided_log(0.01, 3);
        let towards = Vector3::new(0.0, 0.6, -0.8);
        let fit = fit_cone(&points, &towards, &ConeFitConfig::default()).expect("fit");
        let angle = fit.axis.dot(&axis).abs().acos();
        assert!(angle < 0.01, "axis off by {angle} rad");
        // The axis passes through the true axis (distance of the true small end from it).
        let w = small_end - fit.point_on_axis;
        let off_axis = (w - fit.axis.into_inner() * w.dot(&fit.axis)).norm();
        assert!(off_axis < 0.015, "axis {off_axis} m off");
        let (s0, s1) = (fit.s_range_m[0], fit.s_range_m[1]);
        let length = s1 - s0;
        assert!((length - 4.0).abs() < 0.05, "length {length}");
        let (ra, rb) = (fit.radius_at_m(s0), fit.radius_at_m(s1));
        let (r_small, r_large) = (ra.min(rb), ra.max(rb));
        assert!((r_small - 0.12).abs() < 0.012, "small radius {r_small}");
        assert!((r_large - 0.16).abs() < 0.012, "large radius {r_large}");
        assert!(fit.residual_sigma_m < 0.01);
    }

    #[test]
    fn outliers_do_not_move_the_fit() {
        let (mut points, small_end, axis) = one_sided_log(0.005, 5);
        let mut rng = SplitMix(9);
        // 15 % flying pixels up to half a metre off the surface.
        for i in 0..250 {
            let p = points[i * 5].point;
            let off = ((rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64) * 0.5 + 0.05;
            points.push(FitPoint {
                point: p + Vector3::new(0.0, -off, off * 0.3),
                weight: 1.0,
            });
        }
        let fit = fit_cone(
            &points,
            &Vector3::new(0.0, 0.6, -0.8),
            &ConeFitConfig::default(),
        )
        .expect("fit");
        let w = small_end - fit.point_on_axis;
        let off_axis = (w - fit.axis.into_inner() * w.dot(&fit.axis)).norm();
        assert!(off_axis < 0.02, "axis {off_axis} m off");
        assert!(fit.axis.dot(&axis).abs() > 0.9999);
    }

    #[test]
    fn bad_input_is_an_error() {
        let config = ConeFitConfig::default();
        let few = vec![
            FitPoint {
                point: Point3::origin(),
                weight: 1.0
            };
            5
        ];
        assert!(matches!(
            fit_cone(&few, &Vector3::z(), &config),
            Err(ConeFitError::TooFewPoints { .. })
        ));
        let same = vec![
            FitPoint {
                point: Point3::new(1.0, 2.0, 3.0),
                weight: 1.0
            };
            100
        ];
        assert_eq!(
            fit_cone(&same, &Vector3::z(), &config),
            Err(ConeFitError::Degenerate)
        );
        let nan = vec![
            FitPoint {
                point: Point3::new(f64::NAN, 0.0, 0.0),
                weight: 1.0
            };
            100
        ];
        assert!(fit_cone(&nan, &Vector3::z(), &config).is_err());
    }

    #[test]
    fn a_log_on_other_logs_is_not_held_to_the_ground() {
        let ground = GroundPlane {
            normal: Vector3::z(),
            offset_m: 0.0,
            inliers: 100,
        };
        let config = ConeFitConfig::default();
        let fit_at = |axis_height_m: f64, radius_m: f64| {
            ConeFit::along_x(Point3::new(0.0, 5.0, axis_height_m), radius_m, 0.0)
        };
        // A 12 cm log on top of others, its top 0.48 m up, fitted one-sided with twice its
        // radius: the axis is one (wrong) radius above the ground.
        let doubled = fit_at(0.25, 0.23);
        // Without a measured radius only its axis height is checked, and it passes.
        assert!(contact_plausible(&doubled, &ground, None, &config));
        assert!(!contact_plausible(
            &doubled,
            &ground,
            Some((0.12, 0.015)),
            &config
        ));
        // The same log seen well, resting on two others (its top 0.46 m up): not on the ground.
        assert!(!contact_plausible(
            &fit_at(0.34, 0.12),
            &ground,
            Some((0.12, 0.015)),
            &config
        ));
        // A 12 cm log on the ground fitted one-sided with twice its radius: its axis near the
        // ground, its top 0.24 m up, two measured radii. Resting (the axis height alone would
        // say not).
        let deep = fit_at(0.0, 0.24);
        assert!(!contact_plausible(&deep, &ground, None, &config));
        assert!(contact_plausible(
            &deep,
            &ground,
            Some((0.12, 0.015)),
            &config
        ));
        // A log on the ground, its silhouette a little narrow (occluded): still resting.
        let resting = fit_at(0.14, 0.14);
        assert!(contact_plausible(
            &resting,
            &ground,
            Some((0.11, 0.015)),
            &config
        ));
        assert!(!contact_plausible(
            &fit_at(0.40, 0.14),
            &ground,
            None,
            &config
        ));
    }

    #[test]
    fn a_flat_patch_is_not_a_log() {
        // A 2 x 0.5 m patch, 1 cm of noise, seen from above: no cone of log size fits it.
        let mut rng = SplitMix(11);
        let mut unit = || (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
        let points: Vec<FitPoint> = (0..800)
            .map(|_| FitPoint {
                point: Point3::new(
                    2.0 * unit(),
                    5.0 + 0.5 * unit(),
                    0.4 + 0.02 * (unit() - 0.5),
                ),
                weight: 1.0,
            })
            .collect();
        let towards = Vector3::new(0.0, 0.3, -1.0);
        assert_eq!(
            fit_cone(&points, &towards, &ConeFitConfig::default()),
            Err(ConeFitError::Diverged)
        );
    }
}
