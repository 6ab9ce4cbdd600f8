//! The grapple's graspable range (the paper's eq. 1-11) and the log geometry it is judged on.
//!
//! # Concepts
//!
//! - **Grapple frame** (metres): origin at the centre of the graspable area, `x` across the jaws,
//!   `y` up, `z` along the log. The grapple is placed with its centre at the *estimated* grip point
//!   and its `z` axis along the *estimated* log axis ([`world_from_grapple`]); `y` is world up made
//!   orthogonal to `z` (a swinging grapple hangs plumb), `x = y × z`.
//! - **The test point** is the *true* log's cross-section centre at the grip station, expressed in
//!   that grapple frame, plus the roll / yaw error between the estimated and the true axis
//!   ([`CrossSection`], [`cross_section_in_grapple`]).
//! - **Conditions A..G** ([`GraspConditions`]) are reported one by one so the operator can explain a
//!   verdict ("outside: D failed, the log is above the jaws"); [`Grapple::verdict`] combines them.
//!
//! With `b = H/2 + Hc` and the arm pivots `c1 = (a1, b)`, `c2 = (a2, b)`:
//!
//! | | condition | source |
//! |---|---|---|
//! | A | `(x-a1)² + (y-b)² <= R²` (left arm's reach) | eq. 2 |
//! | B | `(x-a2)² + (y-b)² <= R²` (right arm's reach) | eq. 3 |
//! | C | `-L/2 < x < L/2` | eq. 5 |
//! | D | `y < H/2` | eq. 6 |
//! | E | inside the arms' sweep polygon (below) | eq. 7-8 |
//! | F | `abs(roll error) < atan((H - 2y) / (2W))` | eq. 9, reconstructed |
//! | G | `abs(yaw error) < atan((L - 2 abs(x)) / (2W))` | eq. 10, reconstructed |
//!
//! `a1 = -L/2 + sqrt(R² - (H+Hc)²)` (about -0.276 m for the BHS10MMR-3), `a2 = -a1`: the arm tips
//! at full opening, `p1 = (-L/2, -H/2)` and `p2 = (L/2, -H/2)`, lie on the arm circles.
//!
//! # What is reconstructed (the paper's formulas did not survive its text extraction)
//!
//! - **F and G**: the fractions inside the arctangents are our reading of garbled text.
//! - **E**: the paper lists `p1..p6` and says the polygon is formed "with the coordinates c1, c2,
//!   p1, p2 and the trajectory of the arm tips". We take the convex polygon
//!   `p5 -> (p3, p4 on that edge) -> p6 -> p2 -> c2 -> c1 -> p1`, i.e. the convex hull of the pivots
//!   and `p1..p6`. A point on its boundary counts as inside.
//! - **The combination**: the extracted eq. 11 lost its operators; following METHOD.md we require
//!   all of A..G (C included).
//! - **"On the border"**: the paper calls an estimate graspable when the log's cross-section
//!   centre is in `P_in`, and "on the border" when only the upper part of the log is. We test the
//!   centre first; if it fails, we sample the upper half of the cross-section disc (radius at the
//!   station) and call it on the border when any sample is in `P_in`.
//! - **Roll / yaw errors**: the true axis expressed in the grapple frame, `d = (dx, dy, dz)` with
//!   `dz >= 0`, gives yaw (about `y`) `= atan2(dx, dz)` and roll (about `x`) `= atan2(dy,
//!   hypot(dx, dz))`. For the small errors that matter here any decomposition agrees.
//! - **The grip station**: where the true log axis crosses the grapple's `x-y` plane (or, when the
//!   axis is almost parallel to that plane, the axis point nearest to the grapple centre).
//!   Whether that point lies on the log at all is reported ([`CrossSection::station_on_log`]) but,
//!   as in the paper (axial errors are acceptable: the log can be gripped elsewhere), it does not
//!   enter the verdict.
//!
//! Also here, because the simulator and the evaluation both need them: the frustum's centre of
//! gravity ([`frustum_centroid_from_small_end_m`]) and the true grip point "on the top surface
//! above the centre of gravity" ([`Frustum::true_grip_point`]).
//!
//! Everything is a pure function; bad numbers (NaN, degenerate axes) give `false` conditions or
//! `None`, never a panic.

use nalgebra::{Isometry3, Point2, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// World up in the workspace convention (the world frame is z up).
pub const WORLD_UP: Vector3<f64> = Vector3::new(0.0, 0.0, 1.0);

/// Below this `|sin|` two directions count as parallel.
const PARALLEL_EPS: f64 = 1e-6;

/// Why a grapple's dimensions cannot define a graspable range.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum GraspableError {
    #[error("grapple dimension {name} = {value_m} m must be finite and positive")]
    BadDimension { name: &'static str, value_m: f64 },
    #[error(
        "grapple arm length R = {arm_length_m} m cannot reach the open tips: it must exceed \
         H + Hc = {reach_needed_m} m"
    )]
    ArmTooShort {
        arm_length_m: f64,
        reach_needed_m: f64,
    },
}

/// Grapple dimensions (metres). Defaults: Nansei BHS10MMR-3, the paper's grapple.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Grapple {
    /// R: arm length, pivot to tip.
    pub arm_length_m: f64,
    /// L: maximum opening between the tips.
    pub max_opening_m: f64,
    /// H: maximum gripping height (where the closed arms overlap at the centre).
    pub max_grip_height_m: f64,
    /// Hc: from the upper limit of the graspable range up to the arm pivots.
    pub pivot_clearance_m: f64,
    /// W: width between the arms, along the log.
    pub arm_width_m: f64,
}

impl Default for Grapple {
    fn default() -> Self {
        Self::BHS10MMR_3
    }
}

impl Grapple {
    /// The paper's grapple: R 0.660, L 1.430, H 0.458, Hc 0.035, W 0.402 (m).
    pub const BHS10MMR_3: Self = Self {
        arm_length_m: 0.660,
        max_opening_m: 1.430,
        max_grip_height_m: 0.458,
        pivot_clearance_m: 0.035,
        arm_width_m: 0.402,
    };

    /// Checks that the dimensions define a range (all positive, the arms reach the open tips).
    pub fn validate(&self) -> Result<(), GraspableError> {
        for (name, value_m) in [
            ("R", self.arm_length_m),
            ("L", self.max_opening_m),
            ("H", self.max_grip_height_m),
            ("Hc", self.pivot_clearance_m),
            ("W", self.arm_width_m),
        ] {
            if !(value_m.is_finite() && value_m > 0.0) {
                return Err(GraspableError::BadDimension { name, value_m });
            }
        }
        let reach_needed_m = self.max_grip_height_m + self.pivot_clearance_m;
        if self.arm_length_m <= reach_needed_m {
            return Err(GraspableError::ArmTooShort {
                arm_length_m: self.arm_length_m,
                reach_needed_m,
            });
        }
        Ok(())
    }

    /// `b = H/2 + Hc`: height of both arm pivots above the centre of the graspable area.
    pub fn pivot_height_m(&self) -> f64 {
        self.max_grip_height_m / 2.0 + self.pivot_clearance_m
    }

    /// `a1 = -L/2 + sqrt(R² - (H+Hc)²)`: x of the left arm pivot (NaN for an invalid grapple).
    pub fn left_pivot_x_m(&self) -> f64 {
        let rise_m = self.max_grip_height_m + self.pivot_clearance_m;
        -self.max_opening_m / 2.0 + (self.arm_length_m.powi(2) - rise_m.powi(2)).sqrt()
    }

    /// `a2 = -a1`: x of the right arm pivot.
    pub fn right_pivot_x_m(&self) -> f64 {
        -self.left_pivot_x_m()
    }

    /// The left and right arm pivots `c1`, `c2` in the grapple's x-y plane.
    pub fn pivots(&self) -> [Point2<f64>; 2] {
        let b = self.pivot_height_m();
        [
            Point2::new(self.left_pivot_x_m(), b),
            Point2::new(self.right_pivot_x_m(), b),
        ]
    }

    /// The points `p1..p6` of eq. 7-8, in that order.
    pub fn sweep_points(&self) -> [Point2<f64>; 6] {
        let (half_l, half_h) = (self.max_opening_m / 2.0, self.max_grip_height_m / 2.0);
        let (a1, a2) = (self.left_pivot_x_m(), self.right_pivot_x_m());
        let bottom = self.pivot_height_m() - self.arm_length_m;
        [
            Point2::new(-half_l, -half_h),
            Point2::new(half_l, -half_h),
            Point2::new(a1, bottom),
            Point2::new(a2, bottom),
            Point2::new(-half_l, bottom),
            Point2::new(half_l, bottom),
        ]
    }

    /// Condition E's polygon, counter-clockwise (x right, y up): `p5, p3, p4, p6, p2, c2, c1, p1`
    /// (reconstruction, see the module docs). For drawing and for [`Self::conditions`].
    pub fn sweep_polygon(&self) -> [Point2<f64>; 8] {
        let [p1, p2, p3, p4, p5, p6] = self.sweep_points();
        let [c1, c2] = self.pivots();
        [p5, p3, p4, p6, p2, c2, c1, p1]
    }

    /// Conditions A..G for a point `(x_m, y_m)` of the grapple's x-y plane and the roll / yaw
    /// errors of the log there. Any NaN input makes the conditions it enters `false`.
    pub fn conditions(
        &self,
        x_m: f64,
        y_m: f64,
        roll_error_rad: f64,
        yaw_error_rad: f64,
    ) -> GraspConditions {
        let [c1, c2] = self.pivots();
        let r2 = self.arm_length_m.powi(2);
        let half_l = self.max_opening_m / 2.0;
        let two_w = 2.0 * self.arm_width_m;
        let roll_limit_rad = ((self.max_grip_height_m - 2.0 * y_m) / two_w).atan();
        let yaw_limit_rad = ((self.max_opening_m - 2.0 * x_m.abs()) / two_w).atan();
        GraspConditions {
            a_left_arm: (x_m - c1.x).powi(2) + (y_m - c1.y).powi(2) <= r2,
            b_right_arm: (x_m - c2.x).powi(2) + (y_m - c2.y).powi(2) <= r2,
            c_opening: -half_l < x_m && x_m < half_l,
            d_height: y_m < self.max_grip_height_m / 2.0,
            e_sweep: inside_convex_ccw(&self.sweep_polygon(), x_m, y_m),
            f_roll: roll_error_rad.abs() < roll_limit_rad,
            g_yaw: yaw_error_rad.abs() < yaw_limit_rad,
        }
    }

    /// The paper's verdict for the true log's cross-section at the grip station.
    pub fn verdict(&self, section: &CrossSection) -> GraspVerdict {
        let centre = self.conditions(
            section.centre_in_grapple.x,
            section.centre_in_grapple.y,
            section.roll_error_rad,
            section.yaw_error_rad,
        );
        let class = if centre.all() {
            GraspClass::Graspable
        } else if self.upper_half_reachable(section) {
            GraspClass::OnTheBorder
        } else {
            GraspClass::Outside
        };
        GraspVerdict { class, centre }
    }

    /// Whether any sample of the cross-section's upper half disc (centre excluded) is in `P_in`.
    fn upper_half_reachable(&self, section: &CrossSection) -> bool {
        const RINGS: usize = 8;
        const SPOKES: usize = 16;
        let radius_m = section.radius_m;
        if !(radius_m.is_finite() && radius_m > 0.0) {
            return false;
        }
        let (cx, cy) = (section.centre_in_grapple.x, section.centre_in_grapple.y);
        (1..=RINGS).any(|ring| {
            let rho = radius_m * ring as f64 / RINGS as f64;
            (0..=SPOKES).any(|spoke| {
                let phi = std::f64::consts::PI * spoke as f64 / SPOKES as f64;
                self.conditions(
                    cx + rho * phi.cos(),
                    cy + rho * phi.sin(),
                    section.roll_error_rad,
                    section.yaw_error_rad,
                )
                .all()
            })
        })
    }
}

/// `true` when `(x, y)` is inside or on the convex polygon `vertices` (counter-clockwise).
fn inside_convex_ccw(vertices: &[Point2<f64>], x: f64, y: f64) -> bool {
    if !(x.is_finite() && y.is_finite()) {
        return false;
    }
    let n = vertices.len();
    (0..n).all(|i| {
        let (a, b) = (vertices[i], vertices[(i + 1) % n]);
        // Cross product of edge a->b with a->p; >= 0 means p is left of (or on) the edge.
        let cross = (b.x - a.x) * (y - a.y) - (b.y - a.y) * (x - a.x);
        cross >= -1e-12
    })
}

/// Conditions A..G of the graspable range, each reported on its own.
// Seven named conditions of the paper, reported one by one on purpose (not a state machine).
#[allow(clippy::struct_excessive_bools)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct GraspConditions {
    /// A: within the left arm's reach (circle of radius R around `c1`).
    pub a_left_arm: bool,
    /// B: within the right arm's reach (circle of radius R around `c2`).
    pub b_right_arm: bool,
    /// C: between the open tips, `-L/2 < x < L/2`.
    pub c_opening: bool,
    /// D: below the upper limit, `y < H/2`.
    pub d_height: bool,
    /// E: inside the arms' sweep polygon.
    pub e_sweep: bool,
    /// F: roll error within what the jaw height allows at this `y` (reconstructed).
    pub f_roll: bool,
    /// G: yaw error within what the opening allows at this `x` (reconstructed).
    pub g_yaw: bool,
}

impl GraspConditions {
    /// Every condition held.
    pub const ALL: Self = Self {
        a_left_arm: true,
        b_right_arm: true,
        c_opening: true,
        d_height: true,
        e_sweep: true,
        f_roll: true,
        g_yaw: true,
    };

    /// `P_in`: all of A..G.
    pub fn all(&self) -> bool {
        self.a_left_arm
            && self.b_right_arm
            && self.c_opening
            && self.d_height
            && self.e_sweep
            && self.f_roll
            && self.g_yaw
    }

    /// Letters of the conditions that failed, in order (`""` when none did).
    pub fn failed_letters(&self) -> String {
        [
            ('A', self.a_left_arm),
            ('B', self.b_right_arm),
            ('C', self.c_opening),
            ('D', self.d_height),
            ('E', self.e_sweep),
            ('F', self.f_roll),
            ('G', self.g_yaw),
        ]
        .iter()
        .filter(|(_, held)| !held)
        .map(|(letter, _)| *letter)
        .collect()
    }
}

/// The paper's three classes of an estimate.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum GraspClass {
    /// The log's cross-section centre is in `P_in`.
    Graspable,
    /// The centre is not, but part of the log's upper half is: the arms would only graze it or
    /// close into it.
    OnTheBorder,
    /// Neither.
    Outside,
}

/// A verdict with the conditions evaluated at the cross-section centre.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct GraspVerdict {
    pub class: GraspClass,
    /// Conditions A..G at the cross-section centre.
    pub centre: GraspConditions,
}

/// The true log as the grapple sees it: its cross-section at the grip station.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CrossSection {
    /// The true axis point at the station, grapple frame (m); `z` is ~0 unless the axis is
    /// almost parallel to the grapple's x-y plane.
    pub centre_in_grapple: Point3<f64>,
    /// The log's radius there (m).
    pub radius_m: f64,
    /// Rotation about the grapple `x` axis (across the jaws) from the grapple to the true axis.
    pub roll_error_rad: f64,
    /// Rotation about the grapple `y` axis (up) from the grapple to the true axis.
    pub yaw_error_rad: f64,
    /// Whether the station lies between the log's end faces.
    pub station_on_log: bool,
}

/// A log as a truncated cone (world frame, metres).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Frustum {
    /// Centre of the small end face.
    pub small_end: Point3<f64>,
    /// Centre of the large end face.
    pub large_end: Point3<f64>,
    pub small_radius_m: f64,
    pub large_radius_m: f64,
}

impl Frustum {
    /// Axis length between the end-face centres.
    pub fn length_m(&self) -> f64 {
        (self.large_end - self.small_end).norm()
    }

    /// Unit axis from the small to the large end; `None` for a zero-length or non-finite log.
    pub fn axis_unit(&self) -> Option<Vector3<f64>> {
        let axis = self.large_end - self.small_end;
        let length_m = axis.norm();
        (length_m.is_finite() && length_m > 0.0).then(|| axis / length_m)
    }

    /// Radius at distance `from_small_end_m` along the axis (linear taper, not clamped).
    pub fn radius_at_m(&self, from_small_end_m: f64) -> f64 {
        let length_m = self.length_m();
        if length_m <= 0.0 {
            return self.small_radius_m.max(self.large_radius_m);
        }
        self.small_radius_m
            + (self.large_radius_m - self.small_radius_m) * from_small_end_m / length_m
    }

    /// The centre of gravity (solid frustum, uniform density) on the axis.
    pub fn centroid(&self) -> Option<Point3<f64>> {
        let axis = self.axis_unit()?;
        let d_m = frustum_centroid_from_small_end_m(
            self.length_m(),
            self.small_radius_m,
            self.large_radius_m,
        );
        d_m.is_finite().then(|| self.small_end + axis * d_m)
    }

    /// The true grip point: on the top surface line of the log, straight up (perpendicular to the
    /// axis, in the vertical plane through it) from the centre of gravity. `None` for a degenerate
    /// or vertical log.
    pub fn true_grip_point(&self) -> Option<Point3<f64>> {
        let axis = self.axis_unit()?;
        let up = up_perpendicular_to(&axis)?;
        let d_m = frustum_centroid_from_small_end_m(
            self.length_m(),
            self.small_radius_m,
            self.large_radius_m,
        );
        let centroid = self.small_end + axis * d_m;
        let point = centroid + up * self.radius_at_m(d_m);
        point.coords.iter().all(|c| c.is_finite()).then_some(point)
    }
}

/// Distance of a solid frustum's centre of gravity from its small end, along the axis:
/// `l (r1² + 2 r1 r2 + 3 r2²) / (4 (r1² + r1 r2 + r2²))` with `r1` the small and `r2` the large
/// end radius. `l/2` for a cylinder, `3l/4` for a cone with its apex at the "small" end; NaN when
/// both radii are zero.
pub fn frustum_centroid_from_small_end_m(length_m: f64, r_small_m: f64, r_large_m: f64) -> f64 {
    let (r1, r2) = (r_small_m, r_large_m);
    let den = 4.0 * (r1 * r1 + r1 * r2 + r2 * r2);
    if den <= 0.0 {
        // A degenerate log of zero radius: its centre is the middle of its axis.
        return length_m / 2.0;
    }
    length_m * (r1 * r1 + 2.0 * r1 * r2 + 3.0 * r2 * r2) / den
}

/// World up with its component along `axis` (unit) removed, normalised; `None` when `axis` is
/// (almost) vertical.
fn up_perpendicular_to(axis: &Vector3<f64>) -> Option<Vector3<f64>> {
    let up = WORLD_UP - axis * WORLD_UP.dot(axis);
    let norm = up.norm();
    (norm.is_finite() && norm > PARALLEL_EPS).then(|| up / norm)
}

/// The grapple pose for an estimate: origin at `grip_point_in_world`, `z` along
/// `axis_in_world` (any sign, any length), `y` world up made orthogonal to it, `x = y × z`.
/// `None` for a non-finite point, a zero or vertical axis.
pub fn world_from_grapple(
    grip_point_in_world: &Point3<f64>,
    axis_in_world: &Vector3<f64>,
) -> Option<Isometry3<f64>> {
    if !grip_point_in_world.coords.iter().all(|c| c.is_finite()) {
        return None;
    }
    let norm = axis_in_world.norm();
    if !(norm.is_finite() && norm > 0.0) {
        return None;
    }
    let z = axis_in_world / norm;
    let y = up_perpendicular_to(&z)?;
    let x = y.cross(&z);
    let rotation = Rotation3::from_basis_unchecked(&[x, y, z]);
    Some(Isometry3::from_parts(
        Translation3::from(grip_point_in_world.coords),
        UnitQuaternion::from_rotation_matrix(&rotation),
    ))
}

/// Expresses the true log `log` in the grapple placed at `world_from_grapple`: the
/// cross-section at the grip station and the roll / yaw errors (see the module docs).
/// `None` for a degenerate log.
pub fn cross_section_in_grapple(
    world_from_grapple: &Isometry3<f64>,
    log: &Frustum,
) -> Option<CrossSection> {
    let axis_in_world = log.axis_unit()?;
    let grapple_from_world = world_from_grapple.inverse();
    let small_in_grapple = grapple_from_world * log.small_end;
    let mut axis_in_grapple = grapple_from_world * axis_in_world;
    let length_m = log.length_m();
    // Parameter t (metres from the small end) of the station along the axis.
    let t_m = if axis_in_grapple.z.abs() > PARALLEL_EPS {
        -small_in_grapple.z / axis_in_grapple.z
    } else {
        -small_in_grapple.coords.dot(&axis_in_grapple)
    };
    let centre_in_grapple = small_in_grapple + axis_in_grapple * t_m;
    if axis_in_grapple.z < 0.0 {
        axis_in_grapple = -axis_in_grapple;
    }
    let d = axis_in_grapple;
    let section = CrossSection {
        centre_in_grapple,
        radius_m: log.radius_at_m(t_m.clamp(0.0, length_m)),
        roll_error_rad: d.y.atan2(d.x.hypot(d.z)),
        yaw_error_rad: d.x.atan2(d.z),
        station_on_log: (0.0..=length_m).contains(&t_m),
    };
    let finite = section
        .centre_in_grapple
        .coords
        .iter()
        .all(|c| c.is_finite())
        && section.radius_m.is_finite()
        && section.roll_error_rad.is_finite()
        && section.yaw_error_rad.is_finite();
    finite.then_some(section)
}

/// One call for the evaluation: places the grapple at the estimate and judges the true log.
/// `None` when the estimate or the log is degenerate (the caller counts it as not graspable).
pub fn judge_estimate(
    grapple: &Grapple,
    grip_point_in_world: &Point3<f64>,
    axis_in_world: &Vector3<f64>,
    log: &Frustum,
) -> Option<(CrossSection, GraspVerdict)> {
    let pose = world_from_grapple(grip_point_in_world, axis_in_world)?;
    let section = cross_section_in_grapple(&pose, log)?;
    Some((section, grapple.verdict(&section)))
}

#[cfg(test)]
mod tests {
    use super::*;

    const EPS: f64 = 1e-4;
    // Hand-computed (python, from the paper's dimensions): b = 0.264, a1 = -0.276193664585389,
    // b - R = -0.396. A at y = -0.3: x in [-0.61898, 0.06659]; B mirrored.
    const A1: f64 = -0.276_193_664_585_389;

    fn g() -> Grapple {
        Grapple::default()
    }

    fn at(x: f64, y: f64) -> GraspConditions {
        g().conditions(x, y, 0.0, 0.0)
    }

    #[test]
    fn paper_dimensions_and_a1() {
        let grapple = g();
        grapple.validate().expect("valid");
        assert!((grapple.left_pivot_x_m() - A1).abs() < 1e-12);
        assert!((grapple.left_pivot_x_m() - -0.276).abs() < 5e-4);
        assert!((grapple.pivot_height_m() - 0.264).abs() < 1e-12);
        // p1 and p2 lie on the arm circles.
        let [p1, p2, ..] = grapple.sweep_points();
        let [c1, c2] = grapple.pivots();
        assert!(((p1 - c1).norm() - 0.66).abs() < 1e-12);
        assert!(((p2 - c2).norm() - 0.66).abs() < 1e-12);
    }

    #[test]
    fn invalid_grapples_are_reported() {
        let mut short = g();
        short.arm_length_m = 0.4;
        assert!(matches!(
            short.validate(),
            Err(GraspableError::ArmTooShort { .. })
        ));
        let mut nan = g();
        nan.arm_width_m = f64::NAN;
        assert!(matches!(
            nan.validate(),
            Err(GraspableError::BadDimension { name: "W", .. })
        ));
        // An invalid grapple never panics: its conditions are just false.
        assert!(!short.conditions(0.0, 0.0, 0.0, 0.0).all());
    }

    #[test]
    fn centre_of_the_range_is_graspable() {
        assert!(at(0.0, 0.0).all());
        assert_eq!(at(0.0, 0.0).failed_letters(), "");
    }

    #[test]
    fn boundary_a_left_arm() {
        // Right edge of circle A at y = -0.3 is x = 0.066594900.
        assert!(at(0.066_594_9 - EPS, -0.3).a_left_arm);
        assert!(!at(0.066_594_9 + EPS, -0.3).a_left_arm);
        // There, the combined verdict flips on A alone.
        assert!(at(0.066_594_9 - EPS, -0.3).all());
        assert_eq!(at(0.066_594_9 + EPS, -0.3).failed_letters(), "A");
        // Bottom of circle A: (a1, b - R) = (a1, -0.396).
        assert!(at(A1, -0.396 + EPS).a_left_arm);
        assert!(!at(A1, -0.396 - EPS).a_left_arm);
    }

    #[test]
    fn boundary_b_right_arm() {
        assert!(at(-0.066_594_9 + EPS, -0.3).b_right_arm);
        assert!(!at(-0.066_594_9 - EPS, -0.3).b_right_arm);
        assert!(at(-0.066_594_9 + EPS, -0.3).all());
        assert_eq!(at(-0.066_594_9 - EPS, -0.3).failed_letters(), "B");
    }

    #[test]
    fn boundary_c_opening() {
        assert!(at(0.715 - EPS, 0.0).c_opening);
        assert!(!at(0.715 + EPS, 0.0).c_opening);
        assert!(at(-0.715 + EPS, 0.0).c_opening);
        assert!(!at(-0.715 - EPS, 0.0).c_opening);
        // Strict: the boundary itself is outside.
        assert!(!at(0.715, 0.0).c_opening);
    }

    #[test]
    fn boundary_d_height() {
        assert!(at(0.0, 0.229 - EPS).d_height);
        assert!(!at(0.0, 0.229).d_height);
        // At x = 0 the lens of A and B reaches y = 0.863, so D alone decides here.
        assert!(at(0.0, 0.229 - EPS).all());
        assert_eq!(at(0.0, 0.229 + EPS).failed_letters(), "DF");
    }

    #[test]
    fn boundary_e_sweep_polygon() {
        // Edge c2 -> p2 crosses y = 0 at x = 0.511173122 (hand-computed).
        assert!(at(0.511_173_1 - EPS, 0.0).e_sweep);
        assert!(!at(0.511_173_1 + EPS, 0.0).e_sweep);
        assert!(at(-0.511_173_1 + EPS, 0.0).e_sweep);
        assert!(!at(-0.511_173_1 - EPS, 0.0).e_sweep);
        // Bottom edge y = b - R = -0.396, and the pivot height y = b = 0.264.
        assert!(at(0.7, -0.396 + EPS).e_sweep);
        assert!(!at(0.7, -0.396 - EPS).e_sweep);
        assert!(at(0.0, 0.264 - EPS).e_sweep);
        assert!(!at(0.0, 0.264 + EPS).e_sweep);
        // Vertices count as inside.
        assert!(at(0.715, -0.229).e_sweep);
    }

    #[test]
    fn boundary_f_roll() {
        // y = 0: limit atan(0.458 / 0.804) = 0.517805632; y = 0.1: atan(0.258 / 0.804) = 0.310515072.
        assert!(g().conditions(0.0, 0.0, 0.517_805_6 - EPS, 0.0).f_roll);
        assert!(!g().conditions(0.0, 0.0, 0.517_805_6 + EPS, 0.0).f_roll);
        assert!(g().conditions(0.0, 0.0, -0.517_805_6 + EPS, 0.0).f_roll);
        assert!(!g().conditions(0.0, 0.0, -0.517_805_6 - EPS, 0.0).f_roll);
        assert!(g().conditions(0.0, 0.1, 0.310_515_1 - EPS, 0.0).all());
        let c = g().conditions(0.0, 0.1, 0.310_515_1 + EPS, 0.0);
        assert_eq!(c.failed_letters(), "F");
    }

    #[test]
    fn boundary_g_yaw() {
        // x = 0: limit atan(1.43 / 0.804) = 1.058606096; x = 0.1: atan(1.23 / 0.804) = 0.991853498.
        assert!(g().conditions(0.0, 0.0, 0.0, 1.058_606_1 - EPS).g_yaw);
        assert!(!g().conditions(0.0, 0.0, 0.0, 1.058_606_1 + EPS).g_yaw);
        assert!(g().conditions(0.1, 0.0, 0.0, -0.991_853_5 + EPS).all());
        let c = g().conditions(-0.1, 0.0, 0.0, 0.991_853_5 + EPS);
        assert_eq!(c.failed_letters(), "G");
    }

    #[test]
    fn nan_is_never_inside() {
        assert!(!at(f64::NAN, 0.0).all());
        assert!(!at(0.0, f64::NAN).all());
        assert!(!g().conditions(0.0, 0.0, f64::NAN, 0.0).all());
    }

    fn section(x: f64, y: f64, radius_m: f64) -> CrossSection {
        CrossSection {
            centre_in_grapple: Point3::new(x, y, 0.0),
            radius_m,
            roll_error_rad: 0.0,
            yaw_error_rad: 0.0,
            station_on_log: true,
        }
    }

    #[test]
    fn verdict_classes() {
        // Estimate exactly on the top of a 0.15 m-radius log: centre 0.15 below the grapple centre.
        assert_eq!(
            g().verdict(&section(0.0, -0.15, 0.15)).class,
            GraspClass::Graspable
        );
        // Estimate 0.3 m too low: centre at y = -0.45, below the lens (bottom -0.3354), but the
        // log's upper half reaches up to -0.30: on the border.
        let low = g().verdict(&section(0.0, -0.45, 0.15));
        assert_eq!(low.class, GraspClass::OnTheBorder);
        assert!(!low.centre.a_left_arm && !low.centre.b_right_arm);
        // Far to the side: outside.
        assert_eq!(
            g().verdict(&section(1.0, -0.15, 0.15)).class,
            GraspClass::Outside
        );
        // Too high (grapple sits below the log): the upper half does not help.
        assert_eq!(
            g().verdict(&section(0.0, 0.4, 0.15)).class,
            GraspClass::Outside
        );
    }

    #[test]
    fn frustum_centroid() {
        assert!((frustum_centroid_from_small_end_m(4.0, 0.1, 0.1) - 2.0).abs() < 1e-12);
        assert!((frustum_centroid_from_small_end_m(4.0, 0.0, 0.2) - 3.0).abs() < 1e-12);
        // r1 = 0.1, r2 = 0.2, l = 4: 4 * (0.01 + 0.04 + 0.12) / (4 * (0.01 + 0.02 + 0.04)) = 2.428571.
        let d = frustum_centroid_from_small_end_m(4.0, 0.1, 0.2);
        assert!((d - 17.0 / 7.0).abs() < 1e-12);
    }

    fn horizontal_log() -> Frustum {
        Frustum {
            small_end: Point3::new(0.0, 0.0, 0.2),
            large_end: Point3::new(4.0, 0.0, 0.2),
            small_radius_m: 0.1,
            large_radius_m: 0.2,
        }
    }

    #[test]
    fn true_grip_point_is_on_top_above_the_centroid() {
        let log = horizontal_log();
        let grip = log.true_grip_point().expect("horizontal log");
        let d = 17.0 / 7.0;
        let r = 0.1 + 0.1 * d / 4.0;
        assert!((grip - Point3::new(d, 0.0, 0.2 + r)).norm() < 1e-12);
        let vertical = Frustum {
            large_end: Point3::new(0.0, 0.0, 4.2),
            ..log
        };
        assert!(vertical.true_grip_point().is_none());
    }

    #[test]
    fn perfect_estimate_is_graspable() {
        let log = horizontal_log();
        let grip = log.true_grip_point().expect("grip");
        let (section, verdict) =
            judge_estimate(&g(), &grip, &Vector3::new(-1.0, 0.0, 0.0), &log).expect("judged");
        let r = log.radius_at_m(17.0 / 7.0);
        assert!((section.centre_in_grapple.coords.norm() - r).abs() < 1e-9);
        assert!((section.centre_in_grapple.y + r).abs() < 1e-9);
        assert!(section.roll_error_rad.abs() < 1e-12 && section.yaw_error_rad.abs() < 1e-12);
        assert!(section.station_on_log);
        assert_eq!(verdict.class, GraspClass::Graspable);
    }

    #[test]
    fn estimate_errors_map_to_grapple_axes() {
        let log = horizontal_log();
        let grip = log.true_grip_point().expect("grip");
        // Shift the estimate 0.1 m sideways (world +y) and 1 m along the log, and yaw its axis.
        let yaw = 0.2_f64;
        let axis = Vector3::new(yaw.cos(), yaw.sin(), 0.0);
        let estimate = grip + Vector3::new(1.0, 0.1, 0.0);
        let pose = world_from_grapple(&estimate, &axis).expect("pose");
        let section = cross_section_in_grapple(&pose, &log).expect("section");
        assert!((section.yaw_error_rad.abs() - yaw).abs() < 1e-9);
        assert!(section.roll_error_rad.abs() < 1e-9);
        assert!(section.centre_in_grapple.z.abs() < 1e-9);
        assert!(section.station_on_log);
        // Sideways: the station is where the true axis crosses the grapple plane.
        let x = section.centre_in_grapple.x;
        assert!(x.abs() > 0.0 && x.abs() < 0.4, "x = {x}");
        // Off the end of the log: reported, but the verdict ignores it (as in the paper).
        let far = grip + Vector3::new(3.0, 0.0, 0.0);
        let pose = world_from_grapple(&far, &Vector3::x()).expect("pose");
        let section = cross_section_in_grapple(&pose, &log).expect("section");
        assert!(!section.station_on_log);
        // Degenerate estimates give None, not a panic.
        assert!(world_from_grapple(&grip, &Vector3::z()).is_none());
        assert!(world_from_grapple(&grip, &Vector3::zeros()).is_none());
        assert!(world_from_grapple(&Point3::new(f64::NAN, 0.0, 0.0), &Vector3::x()).is_none());
    }

    proptest::proptest! {
        /// The range is mirror-symmetric about x = 0 (A and B swap), and a verdict is graspable
        /// exactly when every condition holds at the centre.
        #[test]
        fn mirror_symmetry_and_verdict_consistency(
            x in -1.0_f64..1.0,
            y in -0.6_f64..0.6,
            roll in -0.8_f64..0.8,
            yaw in -1.2_f64..1.2,
            radius in 0.05_f64..0.25,
        ) {
            let c = g().conditions(x, y, roll, yaw);
            let m = g().conditions(-x, y, roll, -yaw);
            proptest::prop_assert_eq!(c.a_left_arm, m.b_right_arm);
            proptest::prop_assert_eq!(c.b_right_arm, m.a_left_arm);
            proptest::prop_assert_eq!(
                (c.c_opening, c.d_height, c.e_sweep, c.f_roll, c.g_yaw),
                (m.c_opening, m.d_height, m.e_sweep, m.f_roll, m.g_yaw)
            );
            let mut s = section(x, y, radius);
            (s.roll_error_rad, s.yaw_error_rad) = (roll, yaw);
            let v = g().verdict(&s);
            proptest::prop_assert_eq!(v.class == GraspClass::Graspable, c.all());
            proptest::prop_assert_eq!(v.centre, c);
        }
    }

    #[test]
    fn grapple_config_roundtrips_and_defaults() {
        let json = serde_json::to_string(&g()).expect("serialise");
        let back: Grapple = serde_json::from_str(&json).expect("parse");
        assert_eq!(back, g());
        let partial: Grapple = serde_json::from_str(r#"{"arm_width_m": 0.5}"#).expect("parse");
        assert!((partial.arm_width_m - 0.5).abs() < 1e-12);
        assert!((partial.arm_length_m - 0.66).abs() < 1e-12);
    }
}
