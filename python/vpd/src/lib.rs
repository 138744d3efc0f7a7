//! vpd-py owns vpd's Python bindings (the `vpd._vpd` module under the `vpd` package): a log's
//! protobuf topics decoded by vpd-table into Arrow batches and handed to Python through the Arrow
//! C stream interface (`__arrow_c_stream__`), which Polars and pyarrow import without copying;
//! `vpd info`'s summary of any MCAP file; and the paper's lateral CILQR (with VPC), as `vpd control
//! solve --lateral --json` states it. The Python side (vpd/__init__.py) turns the tables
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

#[pymodule]
fn _vpd(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_class::<Table>()?;
    m.add_class::<LateralCilqr>()?;
    m.add_function(wrap_pyfunction!(read, m)?)?;
    m.add_function(wrap_pyfunction!(info_json, m)?)?;
    Ok(())
}
