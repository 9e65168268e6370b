//! Waypoints -> velocity command, the paper's deployment rule (appendix "Real-World Deployment Details").
//!
//! Robot frame at the time of the frame: +x forward, +y left, +yaw counter-clockwise; metres, seconds,
//! radians. With waypoints w_0..w_{m-1} (metres) and a fixed horizon T (seconds):
//!   (v_x, v_y) = w_0 / T                      linear velocity from the first waypoint's displacement (m/s)
//!   ω          = atan2(w_{m-1}.y, w_{m-1}.x) / T   yaw rate towards the final waypoint (rad/s)
//! then speed limits (per axis: forward, backward, lateral, yaw rate) and, given the previous command and
//! the time since it, acceleration limits: the linear change is capped in norm (m/s²), the yaw-rate
//! change per axis (rad/s²).

use ndarray::ArrayView2;

use crate::error::{ensure_finite, shape_str, CoreError, Result};

/// A final waypoint closer than this to the robot (metres) has no meaningful heading: atan2 of float
/// noise around the origin (or of a signed zero) would spin the robot, so the yaw rate is 0 instead.
pub const ORIGIN_RADIUS_M: f64 = 1e-6;

/// A planar velocity command in the robot frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Twist {
    pub vx: f64, // m/s, +forward
    pub vy: f64, // m/s, +left
    pub wz: f64, // rad/s, +counter-clockwise
}

/// Command limits; each is >= 0 and may be +inf (no limit).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    pub max_forward: f64,              // m/s, bound on +v_x
    pub max_backward: f64,             // m/s, bound on -v_x (0 = never reverse)
    pub max_lateral: f64,              // m/s, bound on |v_y|
    pub max_yaw_rate: f64,             // rad/s, bound on |ω|
    pub max_linear_accel: Option<f64>, // m/s², bound on |Δ(v_x, v_y)| / dt
    pub max_yaw_accel: Option<f64>,    // rad/s², bound on |Δω| / dt
}

impl Limits {
    fn validate(&self) -> Result<()> {
        let required = [
            ("max_forward", self.max_forward),
            ("max_backward", self.max_backward),
            ("max_lateral", self.max_lateral),
            ("max_yaw_rate", self.max_yaw_rate),
        ];
        let optional = [
            ("max_linear_accel", self.max_linear_accel),
            ("max_yaw_accel", self.max_yaw_accel),
        ];
        let given = optional
            .iter()
            .filter_map(|&(name, v)| v.map(|v| (name, v)));
        for (name, value) in required.into_iter().chain(given) {
            if value.is_nan() || value < 0.0 {
                return Err(CoreError::value(
                    name,
                    value.to_string(),
                    "a limit >= 0 (inf for none)",
                ));
            }
        }
        Ok(())
    }

    fn clamp(&self, t: Twist) -> Twist {
        // `+ 0.0` turns the -0.0 that clamping to a zero limit yields into a plain 0.0.
        Twist {
            vx: t.vx.clamp(-self.max_backward, self.max_forward) + 0.0,
            vy: t.vy.clamp(-self.max_lateral, self.max_lateral) + 0.0,
            wz: t.wz.clamp(-self.max_yaw_rate, self.max_yaw_rate) + 0.0,
        }
    }
}

/// The command for `waypoints` ([m, 2], metres) over `horizon_s` seconds. `previous` is the last command
/// sent and `dt` the seconds since; acceleration limits apply only when both are given (the first
/// command of a session has nothing to ramp from).
pub fn waypoints_to_velocity(
    waypoints: ArrayView2<'_, f64>,
    horizon_s: f64,
    limits: &Limits,
    previous: Option<Twist>,
    dt: Option<f64>,
) -> Result<Twist> {
    let (m, dims) = waypoints.dim();
    if m == 0 || dims != 2 {
        return Err(CoreError::value(
            "waypoints",
            format!("shape {}", shape_str(waypoints.shape())),
            "shape (m, 2) with m >= 1: (x, y) in metres, robot frame",
        ));
    }
    for (i, w) in waypoints.rows().into_iter().enumerate() {
        if !(w[0].is_finite() && w[1].is_finite()) {
            return Err(CoreError::value(
                format!("waypoints[{i}]"),
                format!("({}, {})", w[0], w[1]),
                "finite (x, y) in metres",
            ));
        }
    }
    if !(horizon_s.is_finite() && horizon_s > 0.0) {
        return Err(CoreError::value(
            "horizon_s",
            horizon_s.to_string(),
            "a finite number of seconds > 0",
        ));
    }
    limits.validate()?;
    if let Some(dt) = dt {
        if !(dt.is_finite() && dt > 0.0) {
            return Err(CoreError::value(
                "dt",
                dt.to_string(),
                "a finite number of seconds > 0",
            ));
        }
    }
    if let Some(p) = previous {
        for (name, v) in [
            ("previous[0]", p.vx),
            ("previous[1]", p.vy),
            ("previous[2]", p.wz),
        ] {
            ensure_finite(name, v)?;
        }
    }

    let (x0, y0) = (waypoints[[0, 0]], waypoints[[0, 1]]);
    let (xf, yf) = (waypoints[[m - 1, 0]], waypoints[[m - 1, 1]]);
    let heading = if xf.hypot(yf) < ORIGIN_RADIUS_M {
        0.0
    } else {
        yf.atan2(xf)
    }; // rad, in (-π, π]
    let target = limits.clamp(Twist {
        vx: x0 / horizon_s,
        vy: y0 / horizon_s,
        wz: heading / horizon_s,
    });

    let ramps = limits.max_linear_accel.is_some() || limits.max_yaw_accel.is_some();
    let (Some(prev), true) = (previous, ramps) else {
        return Ok(target);
    };
    let dt = dt.ok_or_else(|| {
        CoreError::value(
            "dt",
            "None",
            "the seconds since `previous` when an acceleration limit is set",
        )
    })?;
    let mut out = target;
    if let Some(a) = limits.max_linear_accel {
        let (dx, dy) = (target.vx - prev.vx, target.vy - prev.vy);
        let (change, allowed) = (dx.hypot(dy), a * dt); // m/s
        if change > allowed {
            let k = allowed / change;
            out.vx = prev.vx + dx * k;
            out.vy = prev.vy + dy * k;
        }
    }
    if let Some(a) = limits.max_yaw_accel {
        let allowed = a * dt; // rad/s
        out.wz = prev.wz + (target.wz - prev.wz).clamp(-allowed, allowed);
    }
    // A previous command outside today's limits must not leak through the ramp.
    Ok(limits.clamp(out))
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::arr2;
    use std::f64::consts::FRAC_PI_2;

    const FREE: Limits = Limits {
        max_forward: f64::INFINITY,
        max_backward: f64::INFINITY,
        max_lateral: f64::INFINITY,
        max_yaw_rate: f64::INFINITY,
        max_linear_accel: None,
        max_yaw_accel: None,
    };

    #[test]
    fn first_waypoint_sets_linear_and_final_waypoint_sets_yaw() {
        let w = arr2(&[[0.5, 0.25], [1.0, 0.5], [0.0, 2.0]]);
        let t = waypoints_to_velocity(w.view(), 0.5, &FREE, None, None).unwrap();
        assert_eq!(
            t,
            Twist {
                vx: 1.0,
                vy: 0.5,
                wz: FRAC_PI_2 / 0.5
            }
        );
    }

    #[test]
    fn final_waypoint_at_origin_gives_zero_yaw() {
        for origin in [[0.0, 0.0], [-0.0, -0.0], [1e-9, -1e-9]] {
            let w = arr2(&[[0.1, 0.0], origin]);
            assert_eq!(
                waypoints_to_velocity(w.view(), 1.0, &FREE, None, None)
                    .unwrap()
                    .wz,
                0.0
            );
        }
    }

    #[test]
    fn limits_clamp_each_axis_and_accel_ramps_from_previous() {
        let limits = Limits {
            max_forward: 1.0,
            max_backward: 0.0,
            max_lateral: 0.3,
            max_yaw_rate: 0.5,
            max_linear_accel: Some(2.0),
            max_yaw_accel: Some(1.0),
        };
        let back_left = arr2(&[[-1.0, 1.0], [-1.0, 1.0]]);
        let t = waypoints_to_velocity(back_left.view(), 1.0, &limits, None, None).unwrap();
        assert_eq!(
            t,
            Twist {
                vx: 0.0,
                vy: 0.3,
                wz: 0.5
            }
        );
        let ahead = arr2(&[[5.0, 0.0], [5.0, 0.0]]);
        let stopped = Twist {
            vx: 0.0,
            vy: 0.0,
            wz: 0.4,
        };
        let t =
            waypoints_to_velocity(ahead.view(), 1.0, &limits, Some(stopped), Some(0.1)).unwrap();
        assert!((t.vx - 0.2).abs() < 1e-12 && t.vy == 0.0, "{t:?}"); // 2 m/s² over 0.1 s
        assert!((t.wz - 0.3).abs() < 1e-12, "{t:?}"); // 0.4 -> 0 capped at 1 rad/s² · 0.1 s
    }

    #[test]
    fn bad_inputs_are_named() {
        let e = |w: ndarray::Array2<f64>, h: f64, l: &Limits, p: Option<Twist>, dt: Option<f64>| {
            waypoints_to_velocity(w.view(), h, l, p, dt)
                .unwrap_err()
                .to_string()
        };
        let ok = arr2(&[[1.0, 0.0]]);
        assert!(
            e(arr2(&[[1.0, 0.0], [f64::NAN, 0.0]]), 1.0, &FREE, None, None)
                .starts_with("waypoints[1]: got (NaN, 0)")
        );
        assert!(e(ndarray::Array2::zeros((0, 2)), 1.0, &FREE, None, None)
            .starts_with("waypoints: got shape (0, 2)"));
        assert!(e(ok.clone(), 0.0, &FREE, None, None).starts_with("horizon_s: got 0"));
        let neg = Limits {
            max_lateral: -1.0,
            ..FREE
        };
        assert!(e(ok.clone(), 1.0, &neg, None, None).starts_with("max_lateral: got -1"));
        let ramp = Limits {
            max_yaw_accel: Some(1.0),
            ..FREE
        };
        let prev = Some(Twist {
            vx: 0.0,
            vy: 0.0,
            wz: 0.0,
        });
        assert!(e(ok.clone(), 1.0, &ramp, prev, None).starts_with("dt: got None"));
        assert!(e(ok.clone(), 1.0, &ramp, prev, Some(-0.1)).starts_with("dt: got -0.1"));
        let bad_prev = Some(Twist {
            vx: f64::INFINITY,
            vy: 0.0,
            wz: 0.0,
        });
        assert!(e(ok, 1.0, &ramp, bad_prev, Some(0.1)).starts_with("previous[0]: got inf"));
    }
}
