//! gtkit core: the ground-truth engine for FBG shape sensing of continuum manipulators.
//!
//! Pure Rust (no Python): colour segmentation of the red markers, ordering base to tip,
//! stereo correspondence and triangulation, constant-curvature outlier handling, and the
//! per-frame pipeline run over many frames with rayon. `python` (feature "python") is the
//! only module that knows about Python.

pub mod align;
pub mod centre;
pub mod chain;
pub mod colour;
pub mod curve;
pub mod discfit;
pub mod error;
pub mod imageio;
pub mod mc_dropout;
pub mod numerics;
pub mod params;
pub mod pipeline;
pub mod search;
pub mod segment;
pub mod stereo;

pub use error::{Error, Result};

#[cfg(feature = "python")]
mod python;
