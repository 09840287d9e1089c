//! The only file that knows Python: convert inputs, release the GIL around one core call,
//! convert outputs back. No logic lives here.

use pyo3::exceptions::{PyFileNotFoundError, PyOSError, PyValueError};
use pyo3::prelude::*;

use crate::error::Error;

impl From<Error> for PyErr {
    fn from(err: Error) -> PyErr {
        match &err {
            Error::Io { source, .. } if source.kind() == std::io::ErrorKind::NotFound => {
                PyFileNotFoundError::new_err(err.to_string())
            }
            Error::Io { .. } => PyOSError::new_err(err.to_string()),
            Error::InvalidArgument(_) => PyValueError::new_err(err.to_string()),
        }
    }
}

/// Version of the compiled core (same as the Python package).
#[pyfunction]
fn core_version() -> &'static str {
    env!("CARGO_PKG_VERSION")
}

#[pymodule]
fn _gtkit(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(core_version, m)?)?;
    Ok(())
}
