//! vpd-py owns vpd's Python bindings (the `vpd._vpd` module under the `vpd` package): a log's
//! protobuf topics decoded by vpd-table into Arrow batches and handed to Python through the Arrow
//! C stream interface (`__arrow_c_stream__`), which Polars and pyarrow import without copying;
//! `vpd info`'s summary of any MCAP file; the paper's lateral CILQR (with VPC), as `vpd control
//! solve --lateral --json` states it; and the lane post-processing of `vpd infer`
//! (vpd_perception::lanes::process_mask) on a mask from Python. The Python side (vpd/__init__.py) turns the tables
//! into Polars DataFrames.
use arrow_array::ffi_stream::FFI_ArrowArrayStream;
use arrow_array::{RecordBatch, RecordBatchIterator};
use arrow_schema::SchemaRef;
use pyo3::exceptions::{PyOSError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyCapsule;
use std::path::PathBuf;

/// One topic of a log: its Arrow batches, exported to Python on demand.
#[pyclass(module = "vpd._vpd", frozen)]
struct Table {
    #[pyo3(get)]
    topic: String,
    #[pyo3(get)]
    schema_name: String,
    /// Fields without a column: (dotted name, reason).
    #[pyo3(get)]
    left_out: Vec<(String, String)>,
    schema: SchemaRef,
    batches: Vec<RecordBatch>,
}

#[pymethods]
impl Table {
    #[getter]
    fn num_rows(&self) -> usize {
        self.batches.iter().map(RecordBatch::num_rows).sum()
    }

    /// The Arrow PyCapsule stream interface: a fresh stream over the batches each call (the
    /// batches are shared, not copied), so a table can be imported more than once.
    #[pyo3(signature = (requested_schema=None))]
    fn __arrow_c_stream__<'py>(
        &self,
        py: Python<'py>,
        requested_schema: Option<Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyCapsule>> {
        // A requested schema is a hint the producer may ignore (the interface's rules); the
        // columns are what the log holds.
        let _ = requested_schema;
        let reader = RecordBatchIterator::new(self.batches.clone().into_iter().map(Ok), self.schema.clone());
        let stream = FFI_ArrowArrayStream::new(Box::new(reader));
        PyCapsule::new_with_value(py, stream, c"arrow_array_stream")
    }

    fn __repr__(&self) -> String {
        format!(
            "Table(topic={:?}, schema={:?}, rows={}, columns={})",
            self.topic,
            self.schema_name,
            self.num_rows(),
            self.schema.fields().len()
        )
    }
}

fn to_py(e: vpd_table::Error) -> PyErr {
    match e {
        vpd_table::Error::Io { .. } | vpd_table::Error::Log(vpd_log::Error::Io { .. }) => {
            PyOSError::new_err(e.to_string())
        }
        e => PyValueError::new_err(e.to_string()),
    }
}

/// The protobuf topics of `log` (all when `topics` is None) in the log-time range [start, end),
/// as tables; bytes fields only with `with_bytes`. Decoded without the GIL.
#[pyfunction]
#[pyo3(signature = (log, topics=None, start=None, end=None, with_bytes=false))]
fn read(
    py: Python<'_>,
    log: PathBuf,
    topics: Option<Vec<String>>,
    start: Option<u64>,
    end: Option<u64>,
    with_bytes: bool,
) -> PyResult<Vec<Table>> {
    let opts = vpd_table::ExportOptions {
        topics: topics.unwrap_or_default(),
        start,
        end,
        table: vpd_table::TableOptions { with_bytes },
    };
    let tables = py.detach(|| vpd_table::read(&log, &opts)).map_err(to_py)?;
    Ok(tables
        .into_iter()
        .map(|t| Table {
            topic: t.topic,
            schema_name: t.schema_name,
            left_out: t
                .left_out
                .iter()
                .map(|l| {
                    let reason = match l.reason {
                        vpd_table::LeftOutReason::Bytes => "bytes",
                        vpd_table::LeftOutReason::Recursive => "recursive",
                        vpd_table::LeftOutReason::Empty => "empty",
                    };
                    (l.field.clone(), reason.to_string())
                })
                .collect(),
            schema: t.schema,
            batches: t.batches,
        })
        .collect())
}

/// `vpd info --json` of any MCAP file, as a JSON string.
#[pyfunction]
fn info_json(py: Python<'_>, log: PathBuf) -> PyResult<String> {
    let i = py
        .detach(|| vpd_log::info::info(&log))
        .map_err(|e| PyValueError::new_err(e.to_string()))?;
    serde_json::to_string(&i).map_err(|e| PyValueError::new_err(e.to_string()))
}

/// The lateral CILQR of the paper (eqs. 19-24), with the VPC correction when `vpc`: one solver
/// kept between solves, so `warm` starts from the previous plan as `vpd replay` does.
#[pyclass(module = "vpd._vpd")]
struct LateralCilqr {
    params: vpd_control::ControlParams,
    solver: vpd_control::LateralCilqr,
    vpc: bool,
}

#[pymethods]
impl LateralCilqr {
    /// `params_json`: any subset of vpd_control::ControlParams as JSON (the rest the paper's).
    #[new]
    #[pyo3(signature = (params_json=None, vpc=false))]
    fn new(params_json: Option<&str>, vpc: bool) -> PyResult<Self> {
        let params: vpd_control::ControlParams = match params_json {
            Some(j) => serde_json::from_str(j).map_err(|e| {
                PyValueError::new_err(format!(
                    "expected controller parameters (vpd_control::ControlParams) as JSON: {e}"
                ))
            })?,
            None => vpd_control::ControlParams::default(),
        };
        params
            .validate()
            .map_err(|e| PyValueError::new_err(format!("invalid controller parameters: {e}")))?;
        Ok(LateralCilqr {
            solver: vpd_control::LateralCilqr::new(&params, vpc),
            params,
            vpc,
        })
    }

    /// Solves from `state` (offset, offset_rate, heading, heading_rate: m, m/s, rad, rad/s; left
    /// positive) at `speed` m/s; `curvature` (at the car, 10 m ahead) drives the VPC correction.
    /// Returns JSON: the plan, the cost, the solver's report and the command.
    #[pyo3(signature = (state, speed, curvature=(0.0, 0.0), warm=false))]
    fn solve_json(
        &mut self,
        state: [f64; 4],
        speed: f64,
        curvature: (f64, f64),
        warm: bool,
    ) -> PyResult<String> {
        if !state
            .iter()
            .chain([speed, curvature.0, curvature.1].iter())
            .all(|v| v.is_finite())
        {
            return Err(PyValueError::new_err(
                "state, speed and curvature must be finite numbers",
            ));
        }
        if speed <= 0.0 {
            return Err(PyValueError::new_err(format!(
                "speed must be positive, got {speed}"
            )));
        }
        let x0 = nalgebra::Vector4::from(state);
        let report = self.solver.solve(x0, speed, warm);
        let steer_cmd = self.solver.first_steer_rad() / self.params.lateral.steer_max_rad;
        let (cmd, correction) = if self.vpc {
            vpd_control::Vpc::new(self.params.vpc).apply(steer_cmd, curvature.0, curvature.1)
        } else {
            (steer_cmd, 0.0)
        };
        let out = serde_json::json!({
            "plan": self.solver.plan_spec(),
            "cost": report.cost,
            "report": report,
            "command": {
                "steer_cmd": cmd,
                "steer_rad": cmd * self.params.lateral.steer_max_rad,
                "vpc_correction": correction,
            },
        });
        serde_json::to_string(&out).map_err(|e| PyValueError::new_err(e.to_string()))
    }
}

/// The lane post-processing of `vpd infer` for one camera: the bird's-eye view of every mask pixel
/// is computed once here, then [`LaneFitter::fit`] runs `vpd_perception::lanes::process_mask` on
/// each 228 x 228 mask (DBSCAN, the two ego-lane lines, their parallel quadratic fit, offset,
/// heading and curvature).
#[pyclass(module = "vpd._vpd")]
struct LaneFitter {
    geom: vpd_perception::lanes::LaneGeometry,
    scratch: vpd_perception::lanes::LaneScratch,
    /// Where the camera model came from.
    #[pyo3(get)]
    camera: String,
}

const MASK_SIDE: usize = vpd_perception::runtime::INPUT_SIZE;

impl LaneFitter {
    fn with_camera(camera: &vpd_perception::camera::Camera, source: String) -> Self {
        let params = vpd_perception::lanes::LaneParams::default();
        LaneFitter {
            scratch: vpd_perception::lanes::LaneScratch::new(&params),
            geom: vpd_perception::lanes::LaneGeometry::new(camera, params),
            camera: source,
        }
    }
}

fn line_dict<'py>(
    py: Python<'py>,
    l: &vpd_perception::lanes::Line,
) -> PyResult<Bound<'py, pyo3::types::PyDict>> {
    let d = pyo3::types::PyDict::new(py);
    d.set_item("c0", l.c0)?;
    d.set_item("c1", l.c1)?;
    d.set_item("c2", l.c2)?;
    d.set_item("points", l.points)?;
    d.set_item("x_min_m", l.x_min)?;
    d.set_item("x_max_m", l.x_max)?;
    Ok(d)
}

#[pymethods]
impl LaneFitter {
    /// The camera of the frames: `width`, `height` and `k` (the 3 x 3 intrinsics, row-major, as
    /// foxglove.CameraCalibration's K) with the camera's pose on the car (`translation` x, y, z
    /// in m and `rotation` x, y, z, w: the base_link -> camera transform of /tf); all None:
    /// the camera `vpd infer` assumes for a log without calibration (`Camera::default_front`).
    #[new]
    #[pyo3(signature = (width=None, height=None, k=None, translation=None, rotation=None))]
    fn new(
        width: Option<u32>,
        height: Option<u32>,
        k: Option<Vec<f64>>,
        translation: Option<[f64; 3]>,
        rotation: Option<[f64; 4]>,
    ) -> PyResult<Self> {
        use vpd_msgs::foxglove::{CameraCalibration, FrameTransform, Quaternion, Vector3};
        let none =
            width.is_none() && height.is_none() && k.is_none() && translation.is_none() && rotation.is_none();
        let (Some(width), Some(height), Some(k), Some(t), Some(q)) =
            (width, height, k, translation, rotation)
        else {
            if none {
                return Ok(Self::with_camera(
                    &vpd_perception::camera::Camera::default_front(),
                    "default (Camera::default_front, as vpd infer for a log without calibration)".into(),
                ));
            }
            return Err(PyValueError::new_err(
                "expected the calibration's width, height and K with the camera's translation and rotation (all or none)",
            ));
        };
        let calib = CameraCalibration {
            width,
            height,
            k,
            ..Default::default()
        };
        let tf = FrameTransform {
            translation: Some(Vector3 {
                x: t[0],
                y: t[1],
                z: t[2],
            }),
            rotation: Some(Quaternion {
                x: q[0],
                y: q[1],
                z: q[2],
                w: q[3],
            }),
            ..Default::default()
        };
        let cam = vpd_perception::camera::from_msgs(&calib, &tf)
            .map_err(|e| PyValueError::new_err(format!("camera: {e}")))?;
        Ok(Self::with_camera(&cam, "given".into()))
    }

    /// The camera `vpd infer` uses for `log`: its first /camera/front/calibration and the /tf
    /// transform to that camera's frame, else the default camera.
    #[staticmethod]
    fn from_log(py: Python<'_>, log: PathBuf) -> PyResult<Self> {
        let (cam, source) = py.detach(|| {
            let r = vpd_log::LogReader::open(&log).map_err(|e| PyOSError::new_err(e.to_string()))?;
            vpd_perception::pipeline::log_camera(&r).map_err(|e| PyValueError::new_err(e.to_string()))
        })?;
        Ok(Self::with_camera(&cam, source))
    }

    /// Fits the lane lines of one mask: `mask` the 228 x 228 pixels row by row, nonzero = lane.
    /// Returns a dict: valid, left and right (c0, c1, c2 of y = c0 + c1 x + c2 x^2 in the bird's-eye
    /// view, x forward and y left in m from the camera's ground point; points, x_min_m,
    /// x_max_m), offset_m (from the lane centre, left positive), heading_lines_rad, curvature_0,
    /// curvature_10 (1/m, at the car and 10 m ahead), lane_width_m, near (the lane where the lines
    /// are seen nearest: d_m ahead of the car, offset_m, heading_rad, curvature), clusters, lines
    /// (2, or 1 when only one line was found, then `single`: its side, line, y_m, slope and
    /// curvatures).
    fn fit<'py>(&mut self, py: Python<'py>, mask: &[u8]) -> PyResult<Bound<'py, pyo3::types::PyDict>> {
        if mask.len() != MASK_SIDE * MASK_SIDE {
            return Err(PyValueError::new_err(format!(
                "mask has {} pixels, expected {MASK_SIDE} x {MASK_SIDE} = {} (the model's mask size)",
                mask.len(),
                MASK_SIDE * MASK_SIDE
            )));
        }
        let f = vpd_perception::lanes::process_mask(&self.geom, &mut self.scratch, mask);
        let d = pyo3::types::PyDict::new(py);
        d.set_item("valid", f.valid)?;
        d.set_item("left", line_dict(py, &f.left)?)?;
        d.set_item("right", line_dict(py, &f.right)?)?;
        d.set_item("offset_m", f.offset_m)?;
        d.set_item("heading_lines_rad", f.heading_lines_rad)?;
        d.set_item("curvature_0", f.curvature_0)?;
        d.set_item("curvature_10", f.curvature_10)?;
        d.set_item("lane_width_m", f.lane_width_m)?;
        let near = pyo3::types::PyDict::new(py);
        near.set_item("d_m", f.near.d_m)?;
        near.set_item("offset_m", f.near.offset_m)?;
        near.set_item("heading_rad", f.near.heading_rad)?;
        near.set_item("curvature", f.near.curvature)?;
        d.set_item("near", near)?;
        d.set_item("clusters", f.clusters)?;
        // One line found (a tight bend, a line out of view): that line alone, for an estimator
        // that knows the lane's width; /perception/lanes counts it in `lines`.
        d.set_item("lines", f.lines())?;
        match &f.single {
            Some(one) => {
                let s = pyo3::types::PyDict::new(py);
                let side = match one.side {
                    vpd_perception::lanes::LineSide::Left => "left",
                    vpd_perception::lanes::LineSide::Right => "right",
                };
                s.set_item("side", side)?;
                s.set_item("line", line_dict(py, &one.line)?)?;
                s.set_item("y_m", one.y_m)?;
                s.set_item("slope", one.slope)?;
                s.set_item("curvature_0", one.curvature_0)?;
                s.set_item("curvature_10", one.curvature_10)?;
                d.set_item("single", s)?;
            }
            None => d.set_item("single", py.None())?,
        }
        Ok(d)
    }
}

#[pymodule]
fn _vpd(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_class::<Table>()?;
    m.add_class::<LateralCilqr>()?;
    m.add_class::<LaneFitter>()?;
    m.add_function(wrap_pyfunction!(read, m)?)?;
    m.add_function(wrap_pyfunction!(info_json, m)?)?;
    Ok(())
}
