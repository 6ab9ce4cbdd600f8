//! Ray geometry: truncated cones (logs, trunks, crowns), the frustum centre of gravity, and
//! small deterministic hashing helpers.
//!
//! Rays are `origin + t * dir` with `dir` *not* normalised: the renderer builds `dir` so that its
//! camera-frame z component is 1, which makes `t` the depth along the optical axis directly.

use nalgebra::{Point3, Vector3};

/// Which part of a truncated cone a ray hit.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ConeSurface {
    /// The conical mantle (bark).
    Side,
    /// The disc at the `a` end (the small end of a log).
    CapA,
    /// The disc at the `b` end (the large end of a log).
    CapB,
}

/// A solid truncated cone between two axis end centres `a` (radius `radius_a_m`) and `b`
/// (radius `radius_b_m`). Either radius may be zero (a full cone).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TruncatedCone {
    pub a: Point3<f64>,
    /// Unit axis from `a` towards `b`.
    pub axis: Vector3<f64>,
    pub length_m: f64,
    pub radius_a_m: f64,
    pub radius_b_m: f64,
    /// Whether the end discs are solid surfaces (logs: yes; trunks standing in the ground: no).
    pub caps: bool,
    /// Two unit vectors perpendicular to `axis` and to each other (texture coordinates).
    pub across1: Vector3<f64>,
    pub across2: Vector3<f64>,
}

impl TruncatedCone {
    /// Builds the cone between `a` and `b`; `None` if the two ends coincide.
    pub fn new(
        a: Point3<f64>,
        b: Point3<f64>,
        radius_a_m: f64,
        radius_b_m: f64,
        caps: bool,
    ) -> Option<Self> {
        let d = b - a;
        let length_m = d.norm();
        if length_m.is_nan()
            || length_m <= 1e-9
            || !radius_a_m.is_finite()
            || !radius_b_m.is_finite()
        {
            return None;
        }
        let axis = d / length_m;
        let helper = if axis.z.abs() < 0.9 {
            Vector3::z()
        } else {
            Vector3::x()
        };
        let across1 = axis.cross(&helper).normalize();
        let across2 = axis.cross(&across1);
        Some(Self {
            a,
            axis,
            length_m,
            radius_a_m: radius_a_m.max(0.0),
            radius_b_m: radius_b_m.max(0.0),
            caps,
            across1,
            across2,
        })
    }

    /// The other axis end centre.
    pub fn b(&self) -> Point3<f64> {
        self.a + self.axis * self.length_m
    }

    /// Radius change per metre along the axis.
    fn slope(&self) -> f64 {
        (self.radius_b_m - self.radius_a_m) / self.length_m
    }

    /// Radius at axial distance `h_m` from `a`.
    pub fn radius_at(&self, h_m: f64) -> f64 {
        self.radius_a_m + self.slope() * h_m
    }

    /// The largest radius.
    pub fn max_radius_m(&self) -> f64 {
        self.radius_a_m.max(self.radius_b_m)
    }

    /// Nearest intersection with `t` in `(t_min, t_max)`, with the surface hit.
    #[inline]
    pub fn intersect(
        &self,
        origin: &Point3<f64>,
        dir: &Vector3<f64>,
        t_min: f64,
        t_max: f64,
    ) -> Option<(f64, ConeSurface)> {
        let k = self.slope();
        let wo = origin - self.a;
        let ho = wo.dot(&self.axis);
        let hd = dir.dot(&self.axis);
        let ro = self.radius_a_m + k * ho;
        let kd = k * hd;
        let qa = dir.dot(dir) - hd * hd - kd * kd;
        let qb = 2.0 * (wo.dot(dir) - ho * hd - ro * kd);
        let qc = wo.dot(&wo) - ho * ho - ro * ro;
        let mut best: Option<(f64, ConeSurface)> = None;
        let mut t_best = t_max;
        if qa.abs() > 1e-12 {
            let disc = qb * qb - 4.0 * qa * qc;
            if disc >= 0.0 {
                let sq = disc.sqrt();
                // Numerically stable roots.
                let q = -0.5 * (qb + qb.signum() * sq);
                let (mut t0, mut t1) = (q / qa, if q == 0.0 { q / qa } else { qc / q });
                if t0 > t1 {
                    std::mem::swap(&mut t0, &mut t1);
                }
                for t in [t0, t1] {
                    if t > t_min && t < t_best {
                        let h = ho + t * hd;
                        // Reject the mirrored nappe (negative radius) and points off the length.
                        if (0.0..=self.length_m).contains(&h) && ro + kd * t >= 0.0 {
                            t_best = t;
                            best = Some((t, ConeSurface::Side));
                            break;
                        }
                    }
                }
            }
        }
        if self.caps && hd.abs() > 1e-12 {
            for (h_cap, r_cap, surface) in [
                (0.0, self.radius_a_m, ConeSurface::CapA),
                (self.length_m, self.radius_b_m, ConeSurface::CapB),
            ] {
                let t = (h_cap - ho) / hd;
                if t > t_min && t < t_best {
                    let w = wo + dir * t;
                    let q = w - self.axis * h_cap;
                    if q.norm_squared() <= r_cap * r_cap {
                        t_best = t;
                        best = Some((t, surface));
                    }
                }
            }
        }
        best
    }

    /// The ray test prepared for rays from `origin`: the terms that depend only on the origin
    /// are computed once (per frame), see [`ConeFan::row`].
    pub fn fan(&self, origin: &Point3<f64>) -> ConeFan {
        let k = self.slope();
        let wo = origin - self.a;
        let ho = wo.dot(&self.axis);
        let ro = self.radius_a_m + k * ho;
        let ww = wo.dot(&wo);
        let l = self.length_m;
        ConeFan {
            wo,
            axis: self.axis,
            k,
            ho,
            ro,
            qc: ww - ho * ho - ro * ro,
            length_m: l,
            caps: self.caps,
            radius_a_m: self.radius_a_m,
            radius_b_m: self.radius_b_m,
            cap_a: ww,
            cap_b: ww - 2.0 * l * ho + l * l,
        }
    }

    /// Outward unit normal of `surface` at point `p` (assumed on it).
    pub fn normal_at(&self, p: &Point3<f64>, surface: ConeSurface) -> Vector3<f64> {
        match surface {
            ConeSurface::CapA => -self.axis,
            ConeSurface::CapB => self.axis,
            ConeSurface::Side => {
                let w = p - self.a;
                let h = w.dot(&self.axis);
                let q = w - self.axis * h;
                let n = q.norm();
                if n < 1e-12 {
                    return self.across1;
                }
                (q / n - self.axis * self.slope()).normalize()
            }
        }
    }

    /// The 8 corners of the cone's bounding box (oriented along its axis).
    pub fn box_corners(&self) -> [Point3<f64>; 8] {
        let r = self.max_radius_m();
        let mut out = [self.a; 8];
        for (i, c) in out.iter_mut().enumerate() {
            let h = if i & 1 == 0 { 0.0 } else { self.length_m };
            let s1 = if i & 2 == 0 { -r } else { r };
            let s2 = if i & 4 == 0 { -r } else { r };
            *c = self.a + self.axis * h + self.across1 * s1 + self.across2 * s2;
        }
        out
    }
}

/// [`TruncatedCone::intersect`] prepared for one ray origin (see [`TruncatedCone::fan`]).
#[derive(Clone, Copy, Debug)]
pub struct ConeFan {
    wo: Vector3<f64>,
    axis: Vector3<f64>,
    k: f64,
    ho: f64,
    ro: f64,
    qc: f64,
    length_m: f64,
    caps: bool,
    radius_a_m: f64,
    radius_b_m: f64,
    /// `|wo - axis * h|^2` at the two caps (`h` = 0 and `length_m`).
    cap_a: f64,
    cap_b: f64,
}

impl ConeFan {
    /// The test for the row of rays `d0 + du * u` (an image row: `u` is the column).
    #[inline]
    pub fn row(&self, d0: &Vector3<f64>, du: &Vector3<f64>) -> ConeRow {
        ConeRow {
            hd0: d0.dot(&self.axis),
            hdu: du.dot(&self.axis),
            wd0: self.wo.dot(d0),
            wdu: self.wo.dot(du),
            dd0: d0.dot(d0),
            dd1: 2.0 * d0.dot(du),
            dd2: du.dot(du),
            fan: *self,
        }
    }
}

/// [`TruncatedCone::intersect`] for the rays of one image row: every dot product is a
/// polynomial in the column, so a pixel costs a few multiply-adds, a square root and a
/// division.
#[derive(Clone, Copy, Debug)]
pub struct ConeRow {
    hd0: f64,
    hdu: f64,
    wd0: f64,
    wdu: f64,
    dd0: f64,
    dd1: f64,
    dd2: f64,
    fan: ConeFan,
}

impl ConeRow {
    /// Nearest intersection of the ray of column `u` with `t` in `(t_min, t_max)`.
    #[inline]
    pub fn intersect(&self, u: f64, t_min: f64, t_max: f64) -> Option<(f64, ConeSurface)> {
        let f = &self.fan;
        let hd = self.hd0 + self.hdu * u;
        let wd = self.wd0 + self.wdu * u;
        let dd = self.dd0 + (self.dd1 + self.dd2 * u) * u;
        let kd = f.k * hd;
        let qa = dd - hd * hd - kd * kd;
        let qb = 2.0 * (wd - f.ho * hd - f.ro * kd);
        let qc = f.qc;
        let mut best: Option<(f64, ConeSurface)> = None;
        let mut t_best = t_max;
        if qa.abs() > 1e-12 {
            let disc = qb * qb - 4.0 * qa * qc;
            if disc >= 0.0 {
                let sq = disc.sqrt();
                let q = -0.5 * (qb + qb.signum() * sq);
                let (mut t0, mut t1) = (q / qa, if q == 0.0 { q / qa } else { qc / q });
                if t0 > t1 {
                    std::mem::swap(&mut t0, &mut t1);
                }
                for t in [t0, t1] {
                    if t > t_min && t < t_best {
                        let h = f.ho + t * hd;
                        if (0.0..=f.length_m).contains(&h) && f.ro + kd * t >= 0.0 {
                            t_best = t;
                            best = Some((t, ConeSurface::Side));
                            break;
                        }
                    }
                }
            }
        }
        if f.caps && hd.abs() > 1e-12 {
            for (h_cap, r_cap, c, surface) in [
                (0.0, f.radius_a_m, f.cap_a, ConeSurface::CapA),
                (f.length_m, f.radius_b_m, f.cap_b, ConeSurface::CapB),
            ] {
                let t = (h_cap - f.ho) / hd;
                if t > t_min && t < t_best {
                    // |wo + d t - axis h_cap|^2
                    let q2 = c + 2.0 * t * (wd - h_cap * hd) + t * t * dd;
                    if q2 <= r_cap * r_cap {
                        t_best = t;
                        best = Some((t, surface));
                    }
                }
            }
        }
        best
    }
}

/// The frustum centre-of-gravity formula (METHOD.md) lives with the graspable range in
/// `loggrip_common`; the simulator uses that one.
pub use loggrip_common::graspable::frustum_centroid_from_small_end_m;

/// splitmix64: a fast, well-mixed 64-bit hash, used to derive seeds and per-pixel noise.
#[inline]
pub fn mix64(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}

/// A seed derived from a base seed and a list of tags (frame index, purpose, ...).
pub fn derive_seed(seed: u64, tags: &[u64]) -> u64 {
    tags.iter()
        .fold(mix64(seed), |acc, &t| mix64(acc ^ mix64(t)))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cylinder() -> TruncatedCone {
        TruncatedCone::new(
            Point3::new(0.0, 0.0, 0.0),
            Point3::new(4.0, 0.0, 0.0),
            0.5,
            0.5,
            true,
        )
        .unwrap()
    }

    #[test]
    fn ray_hits_cylinder_side_from_above() {
        let c = cylinder();
        let hit = c.intersect(
            &Point3::new(2.0, 0.0, 3.0),
            &Vector3::new(0.0, 0.0, -1.0),
            0.0,
            f64::INFINITY,
        );
        let (t, s) = hit.unwrap();
        assert!((t - 2.5).abs() < 1e-9, "t = {t}");
        assert_eq!(s, ConeSurface::Side);
        let n = c.normal_at(&Point3::new(2.0, 0.0, 0.5), s);
        assert!((n - Vector3::z()).norm() < 1e-9);
    }

    #[test]
    fn ray_hits_cap_end_on() {
        let c = cylinder();
        let (t, s) = c
            .intersect(
                &Point3::new(-3.0, 0.1, 0.2),
                &Vector3::new(1.0, 0.0, 0.0),
                0.0,
                f64::INFINITY,
            )
            .unwrap();
        assert!((t - 3.0).abs() < 1e-9);
        assert_eq!(s, ConeSurface::CapA);
        let (t, s) = c
            .intersect(
                &Point3::new(7.0, 0.1, 0.2),
                &Vector3::new(-2.0, 0.0, 0.0),
                0.0,
                f64::INFINITY,
            )
            .unwrap();
        assert!(
            (t - 1.5).abs() < 1e-9,
            "unnormalised dir: t in units of dir"
        );
        assert_eq!(s, ConeSurface::CapB);
    }

    #[test]
    fn ray_misses_beyond_ends_and_radius() {
        let c = cylinder();
        let down = Vector3::new(0.0, 0.0, -1.0);
        assert!(
            c.intersect(&Point3::new(4.2, 0.0, 3.0), &down, 0.0, f64::INFINITY)
                .is_none()
        );
        assert!(
            c.intersect(&Point3::new(2.0, 0.6, 3.0), &down, 0.0, f64::INFINITY)
                .is_none()
        );
        // t_max limits the search.
        assert!(
            c.intersect(&Point3::new(2.0, 0.0, 3.0), &down, 0.0, 2.0)
                .is_none()
        );
    }

    #[test]
    fn ray_hits_tapered_cone_at_analytic_radius() {
        // Radius 0.1 at x=0 to 0.3 at x=4: at x=2, r=0.2.
        let c = TruncatedCone::new(Point3::origin(), Point3::new(4.0, 0.0, 0.0), 0.1, 0.3, true)
            .unwrap();
        let (t, s) = c
            .intersect(
                &Point3::new(2.0, 0.0, 5.0),
                &Vector3::new(0.0, 0.0, -1.0),
                0.0,
                f64::INFINITY,
            )
            .unwrap();
        assert_eq!(s, ConeSurface::Side);
        assert!((5.0 - t - 0.2).abs() < 1e-9, "surface at z = {}", 5.0 - t);
        // Horizontal ray along y at x=1 (r = 0.15).
        let (t, _) = c
            .intersect(
                &Point3::new(1.0, -2.0, 0.0),
                &Vector3::new(0.0, 1.0, 0.0),
                0.0,
                f64::INFINITY,
            )
            .unwrap();
        assert!((t - (2.0 - 0.15)).abs() < 1e-9);
        // The normal tilts towards the small end.
        let n = c.normal_at(&Point3::new(1.0, -0.15, 0.0), ConeSurface::Side);
        assert!(n.x < 0.0 && n.y < -0.99, "{n:?}");
    }

    #[test]
    fn full_cone_ignores_mirrored_nappe() {
        // Apex at a (radius 0), radius 1 at b; a ray passing beyond the apex must miss.
        let c = TruncatedCone::new(
            Point3::origin(),
            Point3::new(0.0, 0.0, -2.0),
            0.0,
            1.0,
            false,
        )
        .unwrap();
        let hit = c.intersect(
            &Point3::new(0.3, -5.0, 1.0),
            &Vector3::new(0.0, 1.0, 0.0),
            0.0,
            f64::INFINITY,
        );
        assert!(hit.is_none());
    }

    #[test]
    fn ray_from_inside_hits_the_far_wall() {
        let c = cylinder();
        let (t, _) = c
            .intersect(
                &Point3::new(2.0, 0.0, 0.0),
                &Vector3::new(0.0, 0.0, 1.0),
                0.0,
                f64::INFINITY,
            )
            .unwrap();
        assert!((t - 0.5).abs() < 1e-9);
    }

    #[test]
    fn row_test_matches_the_plain_test() {
        let cones = [
            cylinder(),
            TruncatedCone::new(
                Point3::new(1.0, 2.0, 0.2),
                Point3::new(-2.0, 5.0, 0.4),
                0.1,
                0.3,
                true,
            )
            .unwrap(),
            TruncatedCone::new(
                Point3::new(0.5, 4.0, 3.0),
                Point3::new(0.5, 4.0, 9.0),
                1.5,
                0.0,
                false,
            )
            .unwrap(),
        ];
        let origin = Point3::new(0.3, -3.0, 1.8);
        let du = Vector3::new(0.002, 0.0001, -0.0003);
        let mut hits = 0;
        for cone in &cones {
            let fan = cone.fan(&origin);
            for row in 0..40 {
                let d0 = Vector3::new(-1.2, 1.0, 0.6 - 0.03 * f64::from(row));
                let r = fan.row(&d0, &du);
                for u in 0..1280u32 {
                    let uf = f64::from(u);
                    let a = cone.intersect(&origin, &(d0 + du * uf), 0.05, 400.0);
                    let b = r.intersect(uf, 0.05, 400.0);
                    match (a, b) {
                        (None, None) => {}
                        (Some((ta, sa)), Some((tb, sb))) => {
                            assert!((ta - tb).abs() < 1e-9 * ta.max(1.0), "{ta} {tb}");
                            assert_eq!(sa, sb);
                            hits += 1;
                        }
                        _ => panic!("row {row} u {u}: {a:?} vs {b:?}"),
                    }
                }
            }
        }
        assert!(hits > 1000, "{hits}");
    }

    #[test]
    fn frustum_centroid_matches_closed_forms() {
        // Cylinder: the middle.
        assert!((frustum_centroid_from_small_end_m(4.0, 0.2, 0.2) - 2.0).abs() < 1e-12);
        // Full cone (r1 = 0, apex at the small end): 3/4 of the length from the apex.
        assert!((frustum_centroid_from_small_end_m(4.0, 0.0, 0.3) - 3.0).abs() < 1e-12);
        // Hand-computed: l=4, r1=0.1, r2=0.2: 4 (0.01 + 0.04 + 0.12) / (4 (0.01 + 0.02 + 0.04))
        // = 0.68 / 0.28 = 2.428571...
        let x = frustum_centroid_from_small_end_m(4.0, 0.1, 0.2);
        assert!((x - 0.68 / 0.28).abs() < 1e-12, "{x}");
        // Numerical check by slicing the volume.
        let (l, r1, r2) = (4.0, 0.08, 0.2);
        let n = 100_000;
        let (mut m, mut mx) = (0.0, 0.0);
        for i in 0..n {
            let x = (f64::from(i) + 0.5) / f64::from(n) * l;
            let r = r1 + (r2 - r1) * x / l;
            m += r * r;
            mx += r * r * x;
        }
        assert!((mx / m - frustum_centroid_from_small_end_m(l, r1, r2)).abs() < 1e-6);
    }

    #[test]
    fn derived_seeds_differ() {
        assert_ne!(derive_seed(1, &[0]), derive_seed(1, &[1]));
        assert_ne!(derive_seed(1, &[0]), derive_seed(2, &[0]));
        assert_eq!(derive_seed(7, &[3, 4]), derive_seed(7, &[3, 4]));
    }
}
