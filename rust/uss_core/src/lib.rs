//! uss_core: the hot path of uss-serve, in pure Rust (no Python; tested with `cargo test`).
//!
//! - [`preprocess`]: uint8 RGB frames or JPEG bytes -> normalised channels-first model input.
//! - [`roi_align`]: RoIAlign of box/point prompts over token-major encoder output, bit-exact with
//!   torchvision's CPU kernel.
//! - [`memory_bank`]: the per-session ring buffer of frame tokens handed to the step graph as it lies.
//! - [`velocity`]: the paper's waypoint -> (v_x, v_y, ω) rule with speed and acceleration limits.
//! - [`threads`]: the thread budget shared by the kernels (default: the calling thread only).
//!
//! Every fallible function returns [`CoreError`], never panics on bad input.

pub mod error;
mod jpeg;
pub mod memory_bank;
pub mod preprocess;
pub mod roi_align;
pub mod threads;
pub mod velocity;

pub use error::{CoreError, Result};
pub use jpeg::decode_jpeg;
pub use memory_bank::{BankElement, MemoryBank, Tokens};
pub use preprocess::{OutputElement, Preprocess, Resample};
pub use roi_align::RoiAlign;
pub use threads::{num_threads, set_num_threads};
pub use velocity::{waypoints_to_velocity, Limits, Twist};
