//! The only file that knows Python: convert inputs, release the GIL around one core call,
//! convert outputs back. No logic lives here.
//!
//! Calibrations cross as a dict of numpy arrays (`K1, D1, K2, D2, R, T, image_width,
//! image_height`), parameters as a dict `name -> number`, results as a dict of numpy columns
//! that maps 1:1 onto the Parquet schema (status and reason as codes into
//! `status_names()` / `reason_names()`).

use std::path::PathBuf;

use numpy::{
    PyArray1, PyArrayMethods, PyReadonlyArray1, PyReadonlyArray2, PyReadonlyArray3,
    PyUntypedArrayMethods,
};
use pyo3::exceptions::{PyFileNotFoundError, PyOSError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict, PyList};

use crate::colour::{CameraColour, ColourModel, ColourStats};
use crate::error::Error;
use crate::imageio::{decode, FrameBuffer, ReadFailure, RgbImage};
use crate::params::Params;
use crate::pipeline::{self, Anchors, FrameResult, FrameStatus, MarkerSource, Reason};
use crate::stereo::{self, Camera, Mat3, StereoRig};

impl From<Error> for PyErr {
    fn from(err: Error) -> PyErr {
        match &err {
            Error::Io { source, .. } if source.kind() == std::io::ErrorKind::NotFound => {
                PyFileNotFoundError::new_err(err.to_string())
            }
            Error::Io { .. } => PyOSError::new_err(err.to_string()),
            Error::Decode { .. } | Error::InvalidArgument(_) => {
                PyValueError::new_err(err.to_string())
            }
        }
    }
}

/// A fixed-size `R x C` matrix from a 2-D float array, or a ValueError naming `name`.
fn fixed_mat<const R: usize, const C: usize>(
    a: &PyReadonlyArray2<'_, f64>,
    name: &str,
) -> PyResult<[[f64; C]; R]> {
    let v = a.as_array();
    if v.shape() != [R, C] {
        return Err(PyValueError::new_err(format!(
            "{name} must be ({R}, {C}), got {:?}",
            v.shape()
        )));
    }
    let mut m = [[0.0; C]; R];
    for (i, row) in m.iter_mut().enumerate() {
        for (j, x) in row.iter_mut().enumerate() {
            *x = v[[i, j]];
        }
    }
    Ok(m)
}

fn mat3(a: &PyReadonlyArray2<'_, f64>, name: &str) -> PyResult<Mat3> {
    fixed_mat::<3, 3>(a, name)
}

fn vec1(a: &PyReadonlyArray1<'_, f64>) -> Vec<f64> {
    a.as_array().iter().copied().collect()
}

fn rig_from(calib: &Bound<'_, PyDict>) -> PyResult<StereoRig> {
    let get = |k: &str| -> PyResult<Bound<'_, PyAny>> {
        calib
            .get_item(k)?
            .ok_or_else(|| PyValueError::new_err(format!("calibration dict lacks {k}")))
    };
    let k1: PyReadonlyArray2<f64> = get("K1")?.extract()?;
    let k2: PyReadonlyArray2<f64> = get("K2")?.extract()?;
    let r: PyReadonlyArray2<f64> = get("R")?.extract()?;
    let d1: PyReadonlyArray1<f64> = get("D1")?.extract()?;
    let d2: PyReadonlyArray1<f64> = get("D2")?.extract()?;
    let t: PyReadonlyArray1<f64> = get("T")?.extract()?;
    let t = vec1(&t);
    if t.len() != 3 {
        return Err(PyValueError::new_err(format!(
            "T must hold 3 values, got {}",
            t.len()
        )));
    }
    let w: usize = get("image_width")?.extract()?;
    let h: usize = get("image_height")?.extract()?;
    let left = Camera::new(&mat3(&k1, "K1")?, &vec1(&d1))?;
    let right = Camera::new(&mat3(&k2, "K2")?, &vec1(&d2))?;
    Ok(StereoRig::new(
        left,
        right,
        mat3(&r, "R")?,
        [t[0], t[1], t[2]],
        w,
        h,
    )?)
}

fn params_from(params: Option<&Bound<'_, PyDict>>) -> PyResult<Params> {
    let mut pairs: Vec<(String, f64)> = Vec::new();
    if let Some(d) = params {
        for (k, v) in d.iter() {
            pairs.push((k.extract()?, v.extract()?));
        }
    }
    Ok(Params::from_pairs(
        pairs.iter().map(|(k, v)| (k.as_str(), *v)),
    )?)
}

const CAMERA_FIELDS: [&str; 7] = [
    "hue_centre",
    "hue_tol",
    "sat_min",
    "val_min",
    "chroma_min",
    "seed_chroma",
    "edge_chroma",
];

fn camera_to_dict<'py>(py: Python<'py>, c: &CameraColour) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("gains", c.gains.to_vec())?;
    let vals = [
        c.hue_centre,
        c.hue_tol,
        c.sat_min,
        c.val_min,
        c.chroma_min,
        c.seed_chroma,
        c.edge_chroma,
    ];
    for (k, v) in CAMERA_FIELDS.iter().zip(vals) {
        d.set_item(*k, v)?;
    }
    d.set_item("marker_area_px", c.marker_area_px)?;
    let st = PyDict::new(py);
    let s = &c.stats;
    st.set_item("frames_used", s.frames_used)?;
    st.set_item("markers_used", s.markers_used)?;
    st.set_item("peak_chroma_p02", s.peak_chroma_p02)?;
    st.set_item("peak_chroma_median", s.peak_chroma_median)?;
    st.set_item("saturation_p02", s.saturation_p02)?;
    st.set_item("value_p02", s.value_p02)?;
    st.set_item("background_chroma_p999", s.background_chroma_p999)?;
    st.set_item("noise_dn", s.noise_dn)?;
    st.set_item("hue_spread_p995", s.hue_spread_p995)?;
    st.set_item("saddle_chroma_p90", s.saddle_chroma_p90)?;
    d.set_item("stats", st)?;
    Ok(d)
}

fn camera_from(d: &Bound<'_, PyAny>, side: &str) -> PyResult<CameraColour> {
    let get = |k: &str| -> PyResult<f64> {
        d.get_item(k).and_then(|v| v.extract::<f64>()).map_err(|_| {
            PyValueError::new_err(format!("colour model {side}: missing or bad {k:?}"))
        })
    };
    let gains: Vec<f64> = d.get_item("gains").and_then(|v| v.extract()).map_err(|_| {
        PyValueError::new_err(format!("colour model {side}: missing or bad \"gains\""))
    })?;
    if gains.len() != 3 || gains.iter().any(|g| !(g.is_finite() && *g > 0.0)) {
        return Err(PyValueError::new_err(format!(
            "colour model {side}: gains must be 3 positive numbers"
        )));
    }
    let c = CameraColour {
        gains: [gains[0], gains[1], gains[2]],
        hue_centre: get("hue_centre")?,
        hue_tol: get("hue_tol")?,
        sat_min: get("sat_min")?,
        val_min: get("val_min")?,
        chroma_min: get("chroma_min")?,
        seed_chroma: get("seed_chroma")?,
        edge_chroma: get("edge_chroma")?,
        // absent from models written before it was learned: no fallback size
        marker_area_px: match d.get_item("marker_area_px") {
            Ok(v) => v.extract::<f64>().map_err(|_| {
                PyValueError::new_err(format!("colour model {side}: bad \"marker_area_px\""))
            })?,
            Err(_) => 0.0,
        },
        stats: ColourStats::default(),
    };
    c.apply(&Params::default()).validate()?;
    Ok(c)
}

/// `{"left": {...}, "right": {...}}` (see `fit_colour`) or None.
fn colour_from(d: Option<&Bound<'_, PyDict>>) -> PyResult<Option<ColourModel>> {
    let Some(d) = d else { return Ok(None) };
    let side = |k: &str| -> PyResult<CameraColour> {
        let v = d
            .get_item(k)?
            .ok_or_else(|| PyValueError::new_err(format!("colour model: no {k:?} camera")))?;
        camera_from(&v, k)
    };
    Ok(Some(ColourModel {
        left: side("left")?,
        right: side("right")?,
    }))
}

fn anchors_from(a: (f64, f64, f64, f64)) -> Anchors {
    Anchors {
        left: [a.0, a.1],
        right: [a.2, a.3],
    }
}

fn points2(py: Python<'_>, pts: &[[f64; 2]]) -> PyResult<Py<PyAny>> {
    let flat: Vec<f64> = pts.iter().flatten().copied().collect();
    Ok(PyArray1::from_vec(py, flat)
        .reshape([pts.len(), 2])?
        .into_any()
        .unbind())
}

/// Results of a chunk as columns: frame-level and marker-level (`frame_index` into the chunk).
fn columns<'py>(py: Python<'py>, results: &[FrameResult]) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item(
        "status",
        PyArray1::from_vec(py, results.iter().map(|r| r.status as u8).collect()),
    )?;
    d.set_item(
        "reason",
        PyArray1::from_vec(py, results.iter().map(|r| r.reason as u8).collect()),
    )?;
    d.set_item(
        "n_left",
        PyArray1::from_vec(py, results.iter().map(|r| r.n_left as i32).collect()),
    )?;
    d.set_item(
        "n_right",
        PyArray1::from_vec(py, results.iter().map(|r| r.n_right as i32).collect()),
    )?;
    d.set_item(
        "n_outliers",
        PyArray1::from_vec(py, results.iter().map(|r| r.n_outliers as i32).collect()),
    )?;
    d.set_item(
        "max_reproj_err",
        PyArray1::from_vec(py, results.iter().map(|r| r.max_reproj_err).collect()),
    )?;
    d.set_item(
        "n_searched",
        PyArray1::from_vec(py, results.iter().map(|r| r.n_searched as i32).collect()),
    )?;
    d.set_item(
        "n_split",
        PyArray1::from_vec(py, results.iter().map(|r| r.n_split as i32).collect()),
    )?;
    d.set_item(
        "n_tracked",
        PyArray1::from_vec(py, results.iter().map(|r| r.n_tracked as i32).collect()),
    )?;
    d.set_item(
        "n_one_view",
        PyArray1::from_vec(py, results.iter().map(|r| r.n_one_view as i32).collect()),
    )?;
    d.set_item(
        "realigned",
        PyArray1::from_vec(py, results.iter().map(|r| r.realigned).collect()),
    )?;
    d.set_item(
        "detail",
        PyList::new(py, results.iter().map(|r| r.detail.as_str()))?,
    )?;
    let rows: Vec<(usize, usize, &pipeline::MarkerRow)> = results
        .iter()
        .enumerate()
        .flat_map(|(i, r)| r.markers.iter().enumerate().map(move |(k, m)| (i, k, m)))
        .collect();
    let col = |f: &dyn Fn(&pipeline::MarkerRow) -> f64| {
        PyArray1::from_vec(py, rows.iter().map(|(_, _, m)| f(m)).collect())
    };
    d.set_item(
        "frame_index",
        PyArray1::from_vec(py, rows.iter().map(|(i, _, _)| *i as i64).collect()),
    )?;
    d.set_item(
        "marker",
        PyArray1::from_vec(py, rows.iter().map(|(_, k, _)| *k as i32 + 1).collect()),
    )?;
    d.set_item("x", col(&|m| m.xyz[0]))?;
    d.set_item("y", col(&|m| m.xyz[1]))?;
    d.set_item("z", col(&|m| m.xyz[2]))?;
    d.set_item("u_left", col(&|m| m.uv_left[0]))?;
    d.set_item("v_left", col(&|m| m.uv_left[1]))?;
    d.set_item("u_right", col(&|m| m.uv_right[0]))?;
    d.set_item("v_right", col(&|m| m.uv_right[1]))?;
    d.set_item("reproj_err", col(&|m| m.reproj_err))?;
    d.set_item(
        "marker_status",
        PyArray1::from_vec(
            py,
            rows.iter().map(|(_, _, m)| m.substituted as u8).collect(),
        ),
    )?;
    d.set_item(
        "marker_source",
        PyArray1::from_vec(py, rows.iter().map(|(_, _, m)| m.source as u8).collect()),
    )?;
    Ok(d)
}

/// Version of the compiled core (same as the Python package).
#[pyfunction]
fn core_version() -> &'static str {
    env!("CARGO_PKG_VERSION")
}

/// Default extract parameters, `name -> float` (booleans as 0/1), in declaration order.
#[pyfunction]
fn default_params(py: Python<'_>) -> PyResult<Bound<'_, PyDict>> {
    let p = Params::default();
    let d = PyDict::new(py);
    for name in Params::NAMES {
        d.set_item(*name, p.get(name).unwrap())?;
    }
    Ok(d)
}

/// Frame status names indexed by code.
#[pyfunction]
fn status_names() -> Vec<&'static str> {
    FrameStatus::NAMES.to_vec()
}

/// Per-marker source names indexed by code (`markers.parquet` column `source`).
#[pyfunction]
fn source_names() -> Vec<&'static str> {
    MarkerSource::NAMES.to_vec()
}

/// Fit the recording's colour model from a sample of pairs (paths): `{"left": cam, "right":
/// cam}` with per camera `gains` [r, g, b], the colour thresholds (`hue_centre`, `hue_tol`,
/// `sat_min`, `val_min`, `chroma_min`, `seed_chroma`, `edge_chroma`) and `stats`; None when no
/// marker chain was found (the fixed thresholds then apply). `hue`: OpenCV units, None = auto.
#[pyfunction]
#[pyo3(signature = (left, right, params=None, hue=None, num_threads=0))]
fn fit_colour<'py>(
    py: Python<'py>,
    left: Vec<PathBuf>,
    right: Vec<PathBuf>,
    params: Option<&Bound<'py, PyDict>>,
    hue: Option<f64>,
    num_threads: usize,
) -> PyResult<Option<Bound<'py, PyDict>>> {
    let p = params_from(params)?;
    let pairs: Vec<(PathBuf, PathBuf)> = left.into_iter().zip(right).collect();
    let m = py.detach(|| pipeline::fit_colour_paths(&pairs, &p, hue, num_threads))?;
    let Some(m) = m else { return Ok(None) };
    let d = PyDict::new(py);
    d.set_item("left", camera_to_dict(py, &m.left)?)?;
    d.set_item("right", camera_to_dict(py, &m.right)?)?;
    Ok(Some(d))
}

/// Rejection reason names indexed by code ("" = not rejected).
#[pyfunction]
fn reason_names() -> Vec<&'static str> {
    Reason::NAMES.to_vec()
}

/// Validate parameters (raises ValueError naming the bad one).
#[pyfunction]
#[pyo3(signature = (params=None))]
fn check_params(params: Option<&Bound<'_, PyDict>>) -> PyResult<()> {
    params_from(params).map(|_| ())
}

/// Run the pipeline over a chunk of pairs given as paths (None = missing image).
#[pyfunction]
#[pyo3(signature = (left, right, calib, params, anchors, num_threads=0, colour=None))]
#[allow(clippy::too_many_arguments)]
fn extract_chunk<'py>(
    py: Python<'py>,
    left: Vec<Option<PathBuf>>,
    right: Vec<Option<PathBuf>>,
    calib: &Bound<'py, PyDict>,
    params: Option<&Bound<'py, PyDict>>,
    anchors: (f64, f64, f64, f64),
    num_threads: usize,
    colour: Option<&Bound<'py, PyDict>>,
) -> PyResult<Bound<'py, PyDict>> {
    if left.len() != right.len() {
        return Err(PyValueError::new_err(format!(
            "left and right hold {} and {} paths",
            left.len(),
            right.len()
        )));
    }
    let rig = rig_from(calib)?;
    let p = params_from(params)?;
    let a = anchors_from(anchors);
    let cm = colour_from(colour)?;
    let pairs: Vec<pipeline::PathPair> = left.into_iter().zip(right).collect();
    let results =
        py.detach(|| pipeline::run_paths(&pairs, &rig, &a, &p, cm.as_ref(), num_threads))?;
    columns(py, &results)
}

fn rgb_from<'a>(a: &'a PyReadonlyArray3<'_, u8>) -> PyResult<RgbImage<'a>> {
    let s = a.shape();
    if s[2] != 3 {
        return Err(PyValueError::new_err(format!(
            "images must be (H, W, 3) RGB uint8, got {s:?}"
        )));
    }
    // A C-contiguous array is borrowed in place (the borrow guard outlives the detached call);
    // anything else is gathered element by element into an owned copy.
    Ok(match a.as_slice() {
        Ok(v) => RgbImage::borrowed(s[1], s[0], v).unwrap(),
        Err(_) => RgbImage::from_raw(s[1], s[0], a.as_array().iter().copied().collect()).unwrap(),
    })
}

/// Run the pipeline over decoded pairs ((H, W, 3) uint8 RGB arrays).
#[pyfunction]
#[pyo3(signature = (left, right, calib, params, anchors, num_threads=0, colour=None))]
#[allow(clippy::too_many_arguments)]
fn extract_images<'py>(
    py: Python<'py>,
    left: Vec<PyReadonlyArray3<'py, u8>>,
    right: Vec<PyReadonlyArray3<'py, u8>>,
    calib: &Bound<'py, PyDict>,
    params: Option<&Bound<'py, PyDict>>,
    anchors: (f64, f64, f64, f64),
    num_threads: usize,
    colour: Option<&Bound<'py, PyDict>>,
) -> PyResult<Bound<'py, PyDict>> {
    if left.len() != right.len() {
        return Err(PyValueError::new_err(
            "left and right hold different numbers of images",
        ));
    }
    let rig = rig_from(calib)?;
    let p = params_from(params)?;
    let a = anchors_from(anchors);
    let cm = colour_from(colour)?;
    let li: Vec<RgbImage> = left.iter().map(rgb_from).collect::<PyResult<_>>()?;
    let ri: Vec<RgbImage> = right.iter().map(rgb_from).collect::<PyResult<_>>()?;
    let results = py.detach(|| {
        let pairs: Vec<(&RgbImage, &RgbImage)> = li.iter().zip(ri.iter()).collect();
        pipeline::run_images(&pairs, &rig, &a, &p, cm.as_ref(), num_threads)
    })?;
    columns(py, &results)
}

/// Locate marker 1 in both views from a sample of pairs; None when no frame gives a chain.
#[pyfunction]
#[pyo3(signature = (left, right, calib, params=None, num_threads=0, colour=None))]
fn estimate_anchors<'py>(
    py: Python<'py>,
    left: Vec<PathBuf>,
    right: Vec<PathBuf>,
    calib: &Bound<'py, PyDict>,
    params: Option<&Bound<'py, PyDict>>,
    num_threads: usize,
    colour: Option<&Bound<'py, PyDict>>,
) -> PyResult<Option<Bound<'py, PyDict>>> {
    let rig = rig_from(calib)?;
    let p = params_from(params)?;
    let cm = colour_from(colour)?;
    let pairs: Vec<(PathBuf, PathBuf)> = left.into_iter().zip(right).collect();
    let est =
        py.detach(|| pipeline::estimate_anchors(&pairs, &rig, &p, cm.as_ref(), num_threads))?;
    let Some(est) = est else { return Ok(None) };
    let d = PyDict::new(py);
    d.set_item("left", (est.anchors.left[0], est.anchors.left[1]))?;
    d.set_item("right", (est.anchors.right[0], est.anchors.right[1]))?;
    d.set_item("frames_used", est.frames_used)?;
    d.set_item("support", est.support)?;
    d.set_item("ambiguous", est.ambiguous)?;
    Ok(Some(d))
}

/// Everything about one pair given as encoded bytes (None = missing image), for inspection.
#[pyfunction]
#[pyo3(signature = (left, right, calib, params, anchors, colour=None))]
fn analyze_pair_bytes<'py>(
    py: Python<'py>,
    left: Option<&Bound<'py, PyBytes>>,
    right: Option<&Bound<'py, PyBytes>>,
    calib: &Bound<'py, PyDict>,
    params: Option<&Bound<'py, PyDict>>,
    anchors: (f64, f64, f64, f64),
    colour: Option<&Bound<'py, PyDict>>,
) -> PyResult<Bound<'py, PyDict>> {
    let rig = rig_from(calib)?;
    let p = params_from(params)?;
    let cm = colour_from(colour)?;
    let a = anchors_from(anchors);
    let lb: Option<Vec<u8>> = left.map(|b| b.as_bytes().to_vec());
    let rb: Option<Vec<u8>> = right.map(|b| b.as_bytes().to_vec());
    let res = py.detach(|| {
        pipeline::process_bytes(lb.as_deref(), rb.as_deref(), &rig, &a, &p, cm.as_ref())
    });
    let d = columns(py, std::slice::from_ref(&res))?;
    d.set_item("blobs_left", points2(py, &res.blobs_left)?)?;
    d.set_item("blobs_right", points2(py, &res.blobs_right)?)?;
    d.set_item("chain_left", PyArray1::from_vec(py, res.chain_left.clone()))?;
    d.set_item(
        "chain_right",
        PyArray1::from_vec(py, res.chain_right.clone()),
    )?;
    d.set_item("outliers", res.outliers.clone())?;
    Ok(d)
}

/// Segment one (H, W, 3) uint8 RGB image: blob columns u, v (px), area (px), weight, major,
/// minor (px), split, partial (looked partly hidden), refit (its centre from the occluded-disc
/// fit) (bool), sorted by (v, u); plus too_many (bool) and n_components.
#[pyfunction]
#[pyo3(signature = (image, params=None, colour=None, camera=0))]
fn segment_image<'py>(
    py: Python<'py>,
    image: PyReadonlyArray3<'py, u8>,
    params: Option<&Bound<'py, PyDict>>,
    colour: Option<&Bound<'py, PyDict>>,
    camera: usize,
) -> PyResult<Bound<'py, PyDict>> {
    let p = params_from(params)?;
    let cm = colour_from(colour)?;
    let img = rgb_from(&image)?;
    let seg = py.detach(|| match &cm {
        Some(c) => {
            let (q, g) = c.for_camera(camera.min(1), &p);
            crate::segment::segment_with(&img, &q, Some(g))
        }
        None => crate::segment::segment(&img, &p),
    });
    let d = PyDict::new(py);
    let b = &seg.blobs;
    d.set_item("u", PyArray1::from_vec(py, b.iter().map(|x| x.u).collect()))?;
    d.set_item("v", PyArray1::from_vec(py, b.iter().map(|x| x.v).collect()))?;
    d.set_item(
        "area",
        PyArray1::from_vec(py, b.iter().map(|x| x.area).collect()),
    )?;
    d.set_item(
        "weight",
        PyArray1::from_vec(py, b.iter().map(|x| x.weight).collect()),
    )?;
    d.set_item(
        "major",
        PyArray1::from_vec(py, b.iter().map(|x| x.major).collect()),
    )?;
    d.set_item(
        "minor",
        PyArray1::from_vec(py, b.iter().map(|x| x.minor).collect()),
    )?;
    d.set_item(
        "split",
        PyArray1::from_vec(py, b.iter().map(|x| x.split).collect()),
    )?;
    d.set_item(
        "partial",
        PyArray1::from_vec(py, b.iter().map(|x| x.partial).collect()),
    )?;
    d.set_item(
        "refit",
        PyArray1::from_vec(py, b.iter().map(|x| x.refit).collect()),
    )?;
    d.set_item("too_many", seg.too_many)?;
    d.set_item("n_components", seg.n_components)?;
    Ok(d)
}

/// Order blob centroids (B, 2) px into n_markers slots from the anchor (u, v) px: (N,) int64
/// blob indices (-1 = skipped), or None when no chain exists.
#[pyfunction]
#[pyo3(signature = (points, anchor, params=None))]
fn order_chain<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f64>,
    anchor: (f64, f64),
    params: Option<&Bound<'py, PyDict>>,
) -> PyResult<Option<Bound<'py, PyArray1<i64>>>> {
    let p = params_from(params)?;
    let v = points.as_array();
    if v.ncols() != 2 {
        return Err(PyValueError::new_err(format!(
            "points must be (B, 2), got {:?}",
            v.shape()
        )));
    }
    let pts: Vec<[f64; 2]> = v.rows().into_iter().map(|r| [r[0], r[1]]).collect();
    let ch = py.detach(|| crate::chain::order_chain(&pts, [anchor.0, anchor.1], &p));
    Ok(ch.map(|c| PyArray1::from_vec(py, c.slots)))
}

/// Rows of an (N, C) float array as fixed arrays, or a ValueError `what`.
fn rows<const C: usize>(a: &PyReadonlyArray2<'_, f64>, what: &str) -> PyResult<Vec<[f64; C]>> {
    let v = a.as_array();
    if v.ncols() != C {
        return Err(PyValueError::new_err(format!(
            "{what} must be (N, {C}), got {:?}",
            v.shape()
        )));
    }
    Ok(v.rows()
        .into_iter()
        .map(|r| std::array::from_fn(|j| r[j]))
        .collect())
}

/// Undistort pixels (N, 2) to normalised coordinates (N, 2) with the full OpenCV model.
#[pyfunction]
#[pyo3(signature = (points, k, d, iters=20))]
fn undistort_points<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f64>,
    k: PyReadonlyArray2<'py, f64>,
    d: PyReadonlyArray1<'py, f64>,
    iters: usize,
) -> PyResult<Py<PyAny>> {
    let cam = Camera::new(&mat3(&k, "K")?, &vec1(&d))?;
    let pts = rows::<2>(&points, "points")?;
    let out = py.detach(|| stereo::undistort_points(&cam, &pts, iters));
    points2(py, &out)
}

/// Project left-frame points (N, 3) mm into an image with pose (R, T) and lens (K, D): (N, 2) px.
#[pyfunction]
fn project_points<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f64>,
    k: PyReadonlyArray2<'py, f64>,
    d: PyReadonlyArray1<'py, f64>,
    r: PyReadonlyArray2<'py, f64>,
    t: PyReadonlyArray1<'py, f64>,
) -> PyResult<Py<PyAny>> {
    let cam = Camera::new(&mat3(&k, "K")?, &vec1(&d))?;
    let r = mat3(&r, "R")?;
    let t = vec1(&t);
    if points.as_array().ncols() != 3 || t.len() != 3 {
        return Err(PyValueError::new_err("points must be (N, 3) and T (3,)"));
    }
    let pts = rows::<3>(&points, "points")?;
    let t = [t[0], t[1], t[2]];
    let out = py.detach(|| stereo::project_points(&cam, &r, &t, &pts));
    points2(py, &out)
}

/// Linear (DLT) triangulation as cv2.triangulatePoints: P1, P2 (3, 4), x1, x2 (N, 2) -> (N, 3)
/// (NaN rows for points at infinity).
#[pyfunction]
fn triangulate_points<'py>(
    py: Python<'py>,
    p1: PyReadonlyArray2<'py, f64>,
    p2: PyReadonlyArray2<'py, f64>,
    x1: PyReadonlyArray2<'py, f64>,
    x2: PyReadonlyArray2<'py, f64>,
) -> PyResult<Py<PyAny>> {
    let p1 = fixed_mat::<3, 4>(&p1, "projection matrix P1")?;
    let p2 = fixed_mat::<3, 4>(&p2, "projection matrix P2")?;
    if x1.as_array().ncols() != 2 || x1.shape() != x2.shape() {
        return Err(PyValueError::new_err("x1 and x2 must both be (N, 2)"));
    }
    let (a, b) = (rows::<2>(&x1, "x1")?, rows::<2>(&x2, "x2")?);
    let out = py.detach(|| stereo::triangulate_dlt_points(&p1, &p2, &a, &b));
    let flat: Vec<f64> = out.iter().flatten().copied().collect();
    Ok(PyArray1::from_vec(py, flat)
        .reshape([out.len(), 3])?
        .into_any()
        .unbind())
}

/// Decode PNG/JPEG bytes to an (H, W, 3) uint8 RGB array (ValueError when undecodable).
#[pyfunction]
fn decode_image<'py>(py: Python<'py>, data: &Bound<'py, PyBytes>) -> PyResult<Py<PyAny>> {
    let bytes = data.as_bytes().to_vec();
    let img = py.detach(|| decode(&bytes)).map_err(|e| match e {
        ReadFailure::Read(m) | ReadFailure::Decode(m) => {
            PyValueError::new_err(format!("cannot decode image: {m}"))
        }
    })?;
    Ok(PyArray1::from_vec(py, img.data.into_owned())
        .reshape([img.height, img.width, 3])?
        .into_any()
        .unbind())
}

/// Read and decode every file in parallel and drop the pixels (decode-only timing); returns
/// the number of files that decoded.
#[pyfunction]
#[pyo3(signature = (paths, num_threads=0))]
fn decode_only(py: Python<'_>, paths: Vec<PathBuf>, num_threads: usize) -> PyResult<usize> {
    use rayon::prelude::*;
    let n = py.detach(|| -> crate::Result<usize> {
        Ok(pipeline::pool(num_threads)?.install(|| {
            paths
                .par_iter()
                .map_init(FrameBuffer::default, |buf, p| buf.read(p).is_ok())
                .filter(|&ok| ok)
                .count()
        }))
    })?;
    Ok(n)
}

/// (width, height) px of an image file from its header.
#[pyfunction]
fn image_size(path: PathBuf) -> PyResult<(usize, usize)> {
    Ok(crate::imageio::image_size(&path)?)
}

/// `(mean (N, O), std (N, O))` float32 arrays.
type MeanStd<'py> = (
    Bound<'py, numpy::PyArray2<f32>>,
    Bound<'py, numpy::PyArray2<f32>>,
);

/// A ReLU MLP for Monte-Carlo dropout inference (see `mc_dropout.rs`).
#[pyclass(name = "McDropoutMlp", module = "gtkit._gtkit", frozen)]
struct PyMcDropoutMlp {
    inner: crate::mc_dropout::McDropoutMlp,
}

#[pymethods]
impl PyMcDropoutMlp {
    /// `McDropoutMlp(weights, biases, p)`: Linear layers in order, `weights[i]` (out, in)
    /// float32, `biases[i]` (out,) float32, dropout probability `p` after each hidden layer.
    #[new]
    fn new(
        weights: Vec<PyReadonlyArray2<'_, f32>>,
        biases: Vec<PyReadonlyArray1<'_, f32>>,
        p: f32,
    ) -> PyResult<Self> {
        let dims = weights.iter().map(|w| w.as_array().dim()).collect();
        let ws = weights
            .iter()
            .map(|w| w.as_array().iter().copied().collect())
            .collect();
        let bs = biases.iter().map(|b| b.as_array().to_vec()).collect();
        Ok(PyMcDropoutMlp {
            inner: crate::mc_dropout::McDropoutMlp::new(ws, dims, bs, p)?,
        })
    }

    /// `run(x (N, F) float32, k, seed, num_threads) -> (mean (N, O), std (N, O))` float32;
    /// `num_threads` 1 = calling thread, 0 = all cores.
    fn run<'py>(
        &self,
        py: Python<'py>,
        x: PyReadonlyArray2<'py, f32>,
        k: usize,
        seed: u64,
        num_threads: usize,
    ) -> PyResult<MeanStd<'py>> {
        use numpy::IntoPyArray;
        let (n, f) = x.as_array().dim();
        if f != self.inner.n_in() {
            return Err(PyValueError::new_err(format!(
                "McDropoutMlp.run: x has {f} features, the network takes {}",
                self.inner.n_in()
            )));
        }
        let xs = x.as_slice()?;
        let (mean, std) = py.detach(|| self.inner.run(xs, k, seed, num_threads))?;
        let o = self.inner.n_out();
        let to2 =
            |v: Vec<f32>| numpy::ndarray::Array2::from_shape_vec((n, o), v).expect("n * o values");
        Ok((to2(mean).into_pyarray(py), to2(std).into_pyarray(py)))
    }

    /// Dropout probability actually applied (16-bit mask resolution).
    #[getter]
    fn p_effective(&self) -> f64 {
        self.inner.p_effective()
    }
}

#[pymodule]
fn _gtkit(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(core_version, m)?)?;
    m.add_class::<PyMcDropoutMlp>()?;
    m.add_function(wrap_pyfunction!(default_params, m)?)?;
    m.add_function(wrap_pyfunction!(status_names, m)?)?;
    m.add_function(wrap_pyfunction!(reason_names, m)?)?;
    m.add_function(wrap_pyfunction!(source_names, m)?)?;
    m.add_function(wrap_pyfunction!(fit_colour, m)?)?;
    m.add_function(wrap_pyfunction!(check_params, m)?)?;
    m.add_function(wrap_pyfunction!(extract_chunk, m)?)?;
    m.add_function(wrap_pyfunction!(extract_images, m)?)?;
    m.add_function(wrap_pyfunction!(estimate_anchors, m)?)?;
    m.add_function(wrap_pyfunction!(analyze_pair_bytes, m)?)?;
    m.add_function(wrap_pyfunction!(segment_image, m)?)?;
    m.add_function(wrap_pyfunction!(order_chain, m)?)?;
    m.add_function(wrap_pyfunction!(undistort_points, m)?)?;
    m.add_function(wrap_pyfunction!(project_points, m)?)?;
    m.add_function(wrap_pyfunction!(triangulate_points, m)?)?;
    m.add_function(wrap_pyfunction!(decode_image, m)?)?;
    m.add_function(wrap_pyfunction!(decode_only, m)?)?;
    m.add_function(wrap_pyfunction!(image_size, m)?)?;
    Ok(())
}
