//! `waypoints_to_velocity`: a few flops, so it runs with the GIL held (releasing it would cost more).

use pyo3::prelude::*;
use uss_core::{CoreError, Limits, Twist};

use crate::convert::{has_dtype, readonly, three_floats};
use crate::errors::guarded;

const WAYPOINTS: &str = "a float32 or float64 array of shape (m, 2): (x, y) in metres, robot frame";

/// (v_x m/s, v_y m/s, yaw rate rad/s) from waypoints [m, 2] over `horizon_s` seconds (see `_core.pyi`).
#[pyfunction]
#[pyo3(signature = (
    waypoints, horizon_s, *, max_forward, max_backward, max_lateral, max_yaw_rate,
    previous=None, dt=None, max_linear_accel=None, max_yaw_accel=None,
))]
pub fn waypoints_to_velocity(
    waypoints: &Bound<'_, PyAny>,
    horizon_s: f64,
    max_forward: f64,
    max_backward: f64,
    max_lateral: f64,
    max_yaw_rate: f64,
    previous: Option<&Bound<'_, PyAny>>,
    dt: Option<f64>,
    max_linear_accel: Option<f64>,
    max_yaw_accel: Option<f64>,
) -> PyResult<(f64, f64, f64)> {
    guarded("waypoints_to_velocity", || {
        let limits = Limits {
            max_forward,
            max_backward,
            max_lateral,
            max_yaw_rate,
            max_linear_accel,
            max_yaw_accel,
        };
        let previous = previous
            .map(|p| three_floats(p, "previous", "(v_x, v_y, yaw_rate) of the last command"))
            .transpose()?
            .map(|[vx, vy, wz]| Twist { vx, vy, wz });
        let twist = if has_dtype::<f32>(waypoints) {
            let w = readonly::<f32, numpy::Ix2>(waypoints, "waypoints", WAYPOINTS)?;
            let w = w.as_array().mapv(f64::from);
            uss_core::waypoints_to_velocity(w.view(), horizon_s, &limits, previous, dt)?
        } else {
            let w = readonly::<f64, numpy::Ix2>(waypoints, "waypoints", WAYPOINTS)?;
            uss_core::waypoints_to_velocity(w.as_array(), horizon_s, &limits, previous, dt)?
        };
        Ok::<_, CoreError>((twist.vx, twist.vy, twist.wz))
    })
}
