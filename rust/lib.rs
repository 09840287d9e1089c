//! gtkit core: the ground-truth engine for FBG shape sensing of continuum manipulators.
//!
//! Pure Rust (no Python): colour segmentation of the red markers, ordering base to tip,
//! stereo correspondence and triangulation, constant-curvature outlier handling, and the
//! per-frame pipeline run over many frames with rayon. `python` (feature "python") is the
//! only module that knows about Python.

pub mod error;

pub use error::Error;

#[cfg(feature = "python")]
mod python;
