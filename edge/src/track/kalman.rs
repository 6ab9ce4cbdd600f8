//! SORT's constant-velocity Kalman filter on a bounding box.
//!
//! State `x = [cx, cy, s, r, cx', cy', s']` (box centre in pixels, scale `s` = area in px², aspect
//! ratio `r` = width / height, and the velocities of the first three; the aspect ratio is taken as
//! constant), measurement `z = [cx, cy, s, r]`. One step is one frame. The noise matrices are the
//! ones of the original SORT (Bewley et al. 2016, `sort.py`): `R = diag(1, 1, 10, 10)`,
//! `P0 = diag(10, 10, 10, 10, 1e4, 1e4, 1e4)` (unobserved velocities very uncertain),
//! `Q = diag(1, 1, 1, 1, 0.01, 0.01, 1e-4)`.

use nalgebra::{SMatrix, SVector};

type State = SVector<f64, 7>;
type Measurement = SVector<f64, 4>;
type Cov7 = SMatrix<f64, 7, 7>;

/// An axis-aligned box in pixel-edge coordinates: `x1 <= x < x2`, `y1 <= y < y2`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BoxPx {
    pub x1: f64,
    pub y1: f64,
    pub x2: f64,
    pub y2: f64,
}

impl BoxPx {
    /// The box covering the inclusive pixel bbox `[u_min, v_min, u_max, v_max]` of a mask
    /// ([`crate::frame::Instance::bbox_px`]): a one-pixel mask is a 1x1 box.
    pub fn from_inclusive_bbox(bbox_px: [u32; 4]) -> Self {
        let [u0, v0, u1, v1] = bbox_px;
        Self {
            x1: f64::from(u0),
            y1: f64::from(v0),
            x2: f64::from(u1) + 1.0,
            y2: f64::from(v1) + 1.0,
        }
    }

    pub fn width(&self) -> f64 {
        self.x2 - self.x1
    }

    pub fn height(&self) -> f64 {
        self.y2 - self.y1
    }

    pub fn area(&self) -> f64 {
        self.width().max(0.0) * self.height().max(0.0)
    }

    pub fn is_finite(&self) -> bool {
        self.x1.is_finite() && self.y1.is_finite() && self.x2.is_finite() && self.y2.is_finite()
    }

    /// Intersection over union; 0 for disjoint, empty or non-finite boxes.
    pub fn iou(&self, other: &Self) -> f64 {
        let w = (self.x2.min(other.x2) - self.x1.max(other.x1)).max(0.0);
        let h = (self.y2.min(other.y2) - self.y1.max(other.y1)).max(0.0);
        let intersection = w * h;
        let union = self.area() + other.area() - intersection;
        let iou = if union > 0.0 {
            intersection / union
        } else {
            0.0
        };
        if iou.is_finite() { iou } else { 0.0 }
    }

    /// `[cx, cy, s, r]` of this box.
    fn to_measurement(self) -> Measurement {
        let (w, h) = (self.width(), self.height());
        Measurement::new(self.x1 + w / 2.0, self.y1 + h / 2.0, w * h, w / h)
    }

    /// The box of a state; `None` when scale or aspect are not positive.
    fn from_state(x: &State) -> Option<Self> {
        let (s, r) = (x[2], x[3]);
        if !(s > 0.0 && r > 0.0) {
            return None;
        }
        let w = (s * r).sqrt();
        let h = s / w;
        let b = Self {
            x1: x[0] - w / 2.0,
            y1: x[1] - h / 2.0,
            x2: x[0] + w / 2.0,
            y2: x[1] + h / 2.0,
        };
        b.is_finite().then_some(b)
    }
}

/// The filter of one track.
#[derive(Clone, Debug)]
pub struct BoxKalman {
    x: State,
    p: Cov7,
}

impl BoxKalman {
    /// A filter initialised at `bbox` with zero velocity; `None` for an empty or non-finite box.
    pub fn new(bbox: BoxPx) -> Option<Self> {
        if !(bbox.is_finite() && bbox.width() > 0.0 && bbox.height() > 0.0) {
            return None;
        }
        let z = bbox.to_measurement();
        let x = State::from_column_slice(&[z[0], z[1], z[2], z[3], 0.0, 0.0, 0.0]);
        let p = Cov7::from_diagonal(&State::from_column_slice(&[
            10.0, 10.0, 10.0, 10.0, 1e4, 1e4, 1e4,
        ]));
        Some(Self { x, p })
    }

    /// Advances one frame and returns the predicted box (`None` if the state degenerated).
    pub fn predict(&mut self) -> Option<BoxPx> {
        // Keep the predicted area positive (as sort.py does).
        if self.x[2] + self.x[6] <= 0.0 {
            self.x[6] = 0.0;
        }
        let f = transition();
        self.x = f * self.x;
        let q = Cov7::from_diagonal(&State::from_column_slice(&[
            1.0, 1.0, 1.0, 1.0, 0.01, 0.01, 1e-4,
        ]));
        self.p = f * self.p * f.transpose() + q;
        self.current()
    }

    /// Corrects with an observed box; returns `false` (and leaves the state unchanged) when the
    /// box is unusable or the innovation covariance is singular.
    pub fn update(&mut self, bbox: BoxPx) -> bool {
        if !(bbox.is_finite() && bbox.width() > 0.0 && bbox.height() > 0.0) {
            return false;
        }
        let z = bbox.to_measurement();
        let h = SMatrix::<f64, 4, 7>::identity();
        let r = SMatrix::<f64, 4, 4>::from_diagonal(&Measurement::new(1.0, 1.0, 10.0, 10.0));
        let innovation = z - h * self.x;
        let s = h * self.p * h.transpose() + r;
        let Some(s_inv) = s.try_inverse() else {
            return false;
        };
        let k = self.p * h.transpose() * s_inv;
        let x = self.x + k * innovation;
        let p = (Cov7::identity() - k * h) * self.p;
        if x.iter().all(|v| v.is_finite()) && p.iter().all(|v| v.is_finite()) {
            self.x = x;
            self.p = p;
            true
        } else {
            false
        }
    }

    /// The box of the current state.
    pub fn current(&self) -> Option<BoxPx> {
        BoxPx::from_state(&self.x)
    }

    /// Estimated velocity of the box centre, pixels per frame.
    pub fn velocity_px_per_frame(&self) -> (f64, f64) {
        (self.x[4], self.x[5])
    }
}

fn transition() -> Cov7 {
    let mut f = Cov7::identity();
    f[(0, 4)] = 1.0;
    f[(1, 5)] = 1.0;
    f[(2, 6)] = 1.0;
    f
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn box_roundtrips_through_the_state() {
        let b = BoxPx {
            x1: 10.0,
            y1: 20.0,
            x2: 50.0,
            y2: 30.0,
        };
        let kf = BoxKalman::new(b).expect("box");
        let back = kf.current().expect("state");
        assert!((back.x1 - 10.0).abs() < 1e-9 && (back.y2 - 30.0).abs() < 1e-9);
        assert_eq!(
            BoxPx::from_inclusive_bbox([3, 4, 3, 4]),
            BoxPx {
                x1: 3.0,
                y1: 4.0,
                x2: 4.0,
                y2: 5.0
            }
        );
    }

    #[test]
    fn iou_values() {
        let a = BoxPx {
            x1: 0.0,
            y1: 0.0,
            x2: 2.0,
            y2: 2.0,
        };
        let b = BoxPx {
            x1: 1.0,
            y1: 0.0,
            x2: 3.0,
            y2: 2.0,
        };
        assert!((a.iou(&b) - 1.0 / 3.0).abs() < 1e-12);
        assert!((a.iou(&a) - 1.0).abs() < 1e-12);
        let far = BoxPx {
            x1: 5.0,
            x2: 6.0,
            ..a
        };
        assert!(a.iou(&far).abs() < 1e-12);
        let nan = BoxPx { x1: f64::NAN, ..a };
        assert!(a.iou(&nan).abs() < 1e-12);
    }

    #[test]
    fn learns_a_constant_velocity() {
        let mut kf = BoxKalman::new(BoxPx {
            x1: 0.0,
            y1: 0.0,
            x2: 40.0,
            y2: 20.0,
        })
        .expect("box");
        for step in 1..=20 {
            kf.predict();
            let dx = 5.0 * f64::from(step);
            assert!(kf.update(BoxPx {
                x1: dx,
                y1: 0.0,
                x2: 40.0 + dx,
                y2: 20.0,
            }));
        }
        let (vx, vy) = kf.velocity_px_per_frame();
        assert!((vx - 5.0).abs() < 0.2 && vy.abs() < 0.2, "v = ({vx}, {vy})");
        let predicted = kf.predict().expect("box");
        assert!((predicted.x1 - 105.0).abs() < 1.0, "{predicted:?}");
        assert!(!kf.update(BoxPx {
            x1: f64::NAN,
            y1: 0.0,
            x2: 1.0,
            y2: 1.0
        }));
    }
}
