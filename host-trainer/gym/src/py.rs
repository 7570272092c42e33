//! The PyO3 module `robocluster._core`: the Rust half of the Python package `robocluster`
//! (the Gymnasium classes themselves are in `python/robocluster/__init__.py`, over these).
//!
//! Every argument is checked here or in [`crate::env`]; a bad one raises a Python exception
//! whose message names it (`ValueError`, `TypeError`, `RuntimeError`, `OSError`), and
//! nothing changes. Long computations release the GIL.

use std::path::PathBuf;

use numpy::{PyArray1, PyArrayMethods, PyUntypedArray, PyUntypedArrayMethods};
use numpy::{PyArrayDescrMethods, PyReadonlyArrayDyn};
use pyo3::exceptions::{PyOSError, PyRuntimeError, PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyBool, PyDict, PyFloat, PyInt, PyList, PyString, PyTuple};
use serde_json::Value;

use crate::env::{check_action, GymEnv, VecGymEnv, VecStepOut};
use crate::upstream::{self, ConfigSource, ValidSettings, DIMS, STATE_LEN, SUB_ACTIONS};
use crate::GymError;

impl From<GymError> for PyErr {
    fn from(e: GymError) -> PyErr {
        match e {
            GymError::Value(m) | GymError::Config(m) => PyValueError::new_err(m),
            GymError::State(m) | GymError::Internal(m) => PyRuntimeError::new_err(m),
            GymError::Io(m) => PyOSError::new_err(m),
        }
    }
}

/// A Python value (dict, list, str, int, float, bool, None) as JSON; `what` names it in errors.
fn to_json(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<Value> {
    if obj.is_none() {
        return Ok(Value::Null);
    }
    if let Ok(b) = obj.cast::<PyBool>() {
        return Ok(Value::Bool(b.is_true()));
    }
    if let Ok(s) = obj.cast::<PyString>() {
        return Ok(Value::String(s.to_str()?.to_owned()));
    }
    if let Ok(d) = obj.cast::<PyDict>() {
        let mut map = serde_json::Map::new();
        for (k, v) in d.iter() {
            let key: String = k.extract().map_err(|_| {
                PyTypeError::new_err(format!("{what}: keys must be strings, got {k}"))
            })?;
            let value = to_json(&v, &format!("{what}[{key:?}]"))?;
            map.insert(key, value);
        }
        return Ok(Value::Object(map));
    }
    if obj.is_instance_of::<PyList>() || obj.is_instance_of::<PyTuple>() {
        let items: Vec<Bound<'_, PyAny>> = obj.extract()?;
        let values = items
            .iter()
            .enumerate()
            .map(|(i, x)| to_json(x, &format!("{what}[{i}]")))
            .collect::<PyResult<_>>()?;
        return Ok(Value::Array(values));
    }
    if obj.is_instance_of::<PyFloat>() {
        let x: f64 = obj.extract()?;
        return serde_json::Number::from_f64(x)
            .map(Value::Number)
            .ok_or_else(|| PyValueError::new_err(format!("{what}: {x} is not a finite number")));
    }
    if obj.is_instance_of::<PyInt>() || obj.hasattr("__index__")? {
        if let Ok(i) = obj.extract::<i64>() {
            return Ok(Value::from(i));
        }
        if let Ok(u) = obj.extract::<u64>() {
            return Ok(Value::from(u));
        }
        return Err(PyValueError::new_err(format!(
            "{what}: {obj} does not fit in 64 bits"
        )));
    }
    Err(PyTypeError::new_err(format!(
        "{what}: expected a dict, list, str, int, float or bool, got {}",
        obj.get_type().name()?
    )))
}

/// A JSON value as a Python object.
fn to_py<'py>(py: Python<'py>, v: &Value) -> PyResult<Bound<'py, PyAny>> {
    Ok(match v {
        Value::Null => py.None().into_bound(py),
        Value::Bool(b) => PyBool::new(py, *b).to_owned().into_any(),
        Value::Number(n) => match (n.as_u64(), n.as_i64(), n.as_f64()) {
            (Some(u), _, _) => u.into_pyobject(py)?.into_any(),
            (None, Some(i), _) => i.into_pyobject(py)?.into_any(),
            (None, None, Some(x)) => PyFloat::new(py, x).into_any(),
            _ => py.None().into_bound(py),
        },
        Value::String(s) => PyString::new(py, s).into_any(),
        Value::Array(a) => {
            let items = a
                .iter()
                .map(|x| to_py(py, x))
                .collect::<PyResult<Vec<_>>>()?;
            PyList::new(py, items)?.into_any()
        }
        Value::Object(m) => {
            let d = PyDict::new(py);
            for (k, x) in m {
                d.set_item(k, to_py(py, x)?)?;
            }
            d.into_any()
        }
    })
}

/// A settings or reward table from a Python dict.
fn to_table(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<toml::Table> {
    if !obj.is_instance_of::<PyDict>() {
        return Err(PyTypeError::new_err(format!(
            "{what} must be a dict, got {}",
            obj.get_type().name()?
        )));
    }
    let v = to_json(obj, what)?;
    serde_json::from_value(v).map_err(|e| PyValueError::new_err(format!("{what}: {e}")))
}

/// `config`: None (the paper's), a path to a TOML settings file, or a dict of settings.
fn config_source(config: Option<&Bound<'_, PyAny>>) -> PyResult<ConfigSource> {
    let Some(c) = config.filter(|c| !c.is_none()) else {
        return Ok(ConfigSource::Paper);
    };
    if c.is_instance_of::<PyDict>() {
        return Ok(ConfigSource::Table(to_table(c, "config")?));
    }
    match c.extract::<PathBuf>() {
        Ok(p) => Ok(ConfigSource::File(p)),
        Err(_) => Err(PyTypeError::new_err(format!(
            "config must be None, a path to a TOML settings file or a dict of settings, got {}",
            c.get_type().name()?
        ))),
    }
}

/// The settings and reward weights of a constructor's arguments.
fn setup(
    set: Option<i64>,
    battery_wh: Option<f64>,
    config: Option<&Bound<'_, PyAny>>,
    reward: Option<&Bound<'_, PyAny>>,
) -> PyResult<(ValidSettings, upstream::RewardWeights)> {
    let settings = upstream::settings(set, battery_wh, &config_source(config)?)?;
    let table = match reward.filter(|r| !r.is_none()) {
        Some(r) => Some(to_table(r, "reward")?),
        None => None,
    };
    Ok((settings, upstream::reward_weights(table.as_ref())?))
}

/// An integer array of `ndim` dimensions from any array-like, as `(values, shape)`.
fn int_array(obj: &Bound<'_, PyAny>, ndim: usize, what: &str) -> PyResult<(Vec<i64>, Vec<usize>)> {
    let np = obj.py().import("numpy")?;
    let arr = np
        .call_method1("asarray", (obj,))
        .map_err(|e| PyValueError::new_err(format!("{what} is not an array of integers: {e}")))?;
    let untyped = arr.cast::<PyUntypedArray>()?;
    let kind = untyped.dtype().kind();
    if kind != b'i' && kind != b'u' {
        return Err(PyTypeError::new_err(format!(
            "{what} must hold integers, got dtype {}",
            untyped.dtype()
        )));
    }
    let shape = untyped.shape().to_vec();
    if shape.len() != ndim {
        return Err(PyValueError::new_err(format!(
            "{what} must have {ndim} dimension(s), got shape {shape:?}"
        )));
    }
    let as_i64 = arr.call_method1("astype", ("int64",))?;
    let typed: PyReadonlyArrayDyn<'_, i64> = as_i64.extract()?;
    Ok((typed.as_array().iter().copied().collect(), shape))
}

/// `(obs, info)` after a reset.
fn reset_out<'py>(
    py: Python<'py>,
    e: &GymEnv,
) -> PyResult<(Bound<'py, PyArray1<f32>>, Bound<'py, PyDict>)> {
    Ok((PyArray1::from_slice(py, e.state()), step_info(py, e)?))
}

/// The info dict of a step: the episode, the mission's progress, and, once it has ended, its
/// row (`metrics`) as `robocluster evaluate --out FILE.json` writes it.
fn step_info<'py>(py: Python<'py>, e: &GymEnv) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    if let Some(ep) = e.episode() {
        d.set_item("episode_index", ep.index)?;
        d.set_item("mission_seed", ep.seed)?;
    }
    let (iterations, auctions, min_battery) = e.progress();
    d.set_item("iteration", iterations)?;
    d.set_item("auctions", auctions)?;
    d.set_item("min_battery", min_battery)?;
    if e.ended() {
        if let Some(row) = e.row() {
            d.set_item("metrics", to_py(py, &upstream::row_json(&row)?)?)?;
        }
    }
    Ok(d)
}

/// One mission environment (the core of `robocluster.MissionEnv`).
#[pyclass(name = "CoreEnv", module = "robocluster._core")]
struct PyEnv {
    env: GymEnv,
    settings: ValidSettings,
}

#[pymethods]
impl PyEnv {
    #[new]
    #[pyo3(signature = (set=Some(1), battery_wh=Some(325.0), config=None, reward=None))]
    fn new(
        set: Option<i64>,
        battery_wh: Option<f64>,
        config: Option<&Bound<'_, PyAny>>,
        reward: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<Self> {
        let (settings, weights) = setup(set, battery_wh, config, reward)?;
        Ok(PyEnv {
            env: GymEnv::new(settings, weights),
            settings,
        })
    }

    /// Seed the episode stream: episode k is mission `derive_seed(base, k)`.
    fn seed(&mut self, base: u64) {
        self.env.seed(base);
    }

    /// Whether the episode stream is seeded.
    #[getter]
    fn seeded(&self) -> bool {
        self.env.is_seeded()
    }

    /// Start the next episode of the seeded stream: `(obs, info)`.
    fn reset<'py>(
        &mut self,
        py: Python<'py>,
    ) -> PyResult<(Bound<'py, PyArray1<f32>>, Bound<'py, PyDict>)> {
        self.env.reset()?;
        reset_out(py, &self.env)
    }

    /// Start the mission seeded `mission_seed`: `(obs, info)`.
    fn reset_to_mission<'py>(
        &mut self,
        py: Python<'py>,
        mission_seed: u64,
    ) -> PyResult<(Bound<'py, PyArray1<f32>>, Bound<'py, PyDict>)> {
        self.env.reset_to_mission(mission_seed);
        reset_out(py, &self.env)
    }

    /// Decide the open auction: `(obs, reward, terminated, truncated, info)`.
    #[allow(clippy::type_complexity)]
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        action: &Bound<'py, PyAny>,
    ) -> PyResult<(
        Bound<'py, PyArray1<f32>>,
        f64,
        bool,
        bool,
        Bound<'py, PyDict>,
    )> {
        let (a, _) = int_array(action, 1, "action")?;
        let s = self.env.step(&a)?;
        let obs = PyArray1::from_slice(py, self.env.state());
        Ok((
            obs,
            s.reward as f64,
            s.terminated,
            s.truncated,
            step_info(py, &self.env)?,
        ))
    }

    /// The mission's row so far (`outcome` is `running` until the end), or None.
    fn row<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyAny>>> {
        self.env
            .row()
            .map(|r| to_py(py, &upstream::row_json(&r)?))
            .transpose()
    }

    /// The settings in force, as a dict of the TOML settings file's keys.
    #[getter]
    fn settings<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let v = serde_json::to_value(self.settings)
            .map_err(|e| PyRuntimeError::new_err(format!("settings: {e}")))?;
        to_py(py, &v)
    }
}

/// N mission environments stepped in one call (the core of `robocluster.VecMissionEnv`).
#[pyclass(name = "CoreVecEnv", module = "robocluster._core")]
struct PyVecEnv {
    env: VecGymEnv,
    out: VecStepOut,
}

/// The per-environment episode and mission seed, as two numpy arrays.
fn episodes<'py>(
    py: Python<'py>,
    v: &VecGymEnv,
) -> (Bound<'py, PyArray1<u64>>, Bound<'py, PyArray1<u64>>) {
    let (idx, seeds): (Vec<u64>, Vec<u64>) = v
        .envs()
        .iter()
        .map(|e| e.episode().map_or((0, 0), |ep| (ep.index, ep.seed)))
        .unzip();
    (PyArray1::from_vec(py, idx), PyArray1::from_vec(py, seeds))
}

#[pymethods]
impl PyVecEnv {
    #[new]
    #[pyo3(signature = (num_envs, set=Some(1), battery_wh=Some(325.0), config=None, reward=None))]
    fn new(
        num_envs: i64,
        set: Option<i64>,
        battery_wh: Option<f64>,
        config: Option<&Bound<'_, PyAny>>,
        reward: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<Self> {
        let n = usize::try_from(num_envs)
            .ok()
            .filter(|&n| (1..=1_000_000).contains(&n))
            .ok_or_else(|| {
                PyValueError::new_err(format!("num_envs must be 1 to 1000000, got {num_envs}"))
            })?;
        let (settings, weights) = setup(set, battery_wh, config, reward)?;
        Ok(PyVecEnv {
            env: VecGymEnv::new(n, settings, weights)?,
            out: VecStepOut::default(),
        })
    }

    /// Seed environment i with `seeds[i]` and start its first episode:
    /// `(obs, episodes, mission_seeds)`.
    #[allow(clippy::type_complexity)]
    fn reset<'py>(
        &mut self,
        py: Python<'py>,
        seeds: Vec<u64>,
    ) -> PyResult<(
        Bound<'py, PyAny>,
        Bound<'py, PyArray1<u64>>,
        Bound<'py, PyArray1<u64>>,
    )> {
        let mut states = Vec::new();
        self.env.reset(&seeds, &mut states)?;
        let n = self.env.len();
        let obs = PyArray1::from_vec(py, states)
            .reshape([n, STATE_LEN])?
            .into_any();
        let (idx, ms) = episodes(py, &self.env);
        Ok((obs, idx, ms))
    }

    /// Step every environment (`actions` of shape (N, 7)); ended episodes restart at once.
    /// Returns `(obs, rewards, terminated, truncated, episodes, mission_seeds, finals)` with
    /// `finals` a list of `(i, final_obs, metrics)` for the episodes that ended.
    #[allow(clippy::type_complexity)]
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        actions: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyTuple>> {
        let n = self.env.len();
        let (a, shape) = int_array(actions, 2, "actions")?;
        if shape != [n, DIMS] {
            return Err(PyValueError::new_err(format!(
                "actions must have shape ({n}, {DIMS}), got {shape:?}"
            )));
        }
        let (env, out) = (&mut self.env, &mut self.out);
        py.detach(|| env.step(&a, out))?;
        let finals = PyList::empty(py);
        for (i, f) in self.out.finals.iter().enumerate() {
            if let Some(f) = f {
                let row = to_py(py, &upstream::row_json(&f.row)?)?;
                finals.append((i, PyArray1::from_slice(py, &f.state), row))?;
            }
        }
        let obs = PyArray1::from_slice(py, &self.out.states).reshape([n, STATE_LEN])?;
        let (idx, ms) = episodes(py, &self.env);
        (
            obs,
            PyArray1::from_slice(py, &self.out.rewards),
            PyArray1::from_slice(py, &self.out.terminated),
            PyArray1::from_slice(py, &self.out.truncated),
            idx,
            ms,
            finals,
        )
            .into_pyobject(py)
    }

    /// Number of environments.
    #[getter]
    fn num_envs(&self) -> usize {
        self.env.len()
    }
}

/// Check an action (7 levels in range) and return it as a list of ints.
#[pyfunction(name = "check_action")]
fn py_check_action(action: &Bound<'_, PyAny>) -> PyResult<Vec<usize>> {
    let (a, _) = int_array(action, 1, "action")?;
    Ok(check_action(&a)?.to_vec())
}

/// `derive_seed(seed, index)`: the seed of mission `index` of a run seeded `seed`.
#[pyfunction]
fn derive_seed(seed: u64, index: u64) -> u64 {
    upstream::derive_seed(seed, index)
}

/// The 95 % Wilson interval `[low, high]` of `k` failures in `n` missions (the CLI's).
#[pyfunction]
fn wilson95(k: usize, n: usize) -> [f64; 2] {
    upstream::wilson95(k, n)
}

/// The rows (`info["metrics"]` dicts) summarised as `robocluster evaluate` summarises them.
#[pyfunction]
fn summarize<'py>(py: Python<'py>, rows: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
    let rows = upstream::rows_from_json(to_json(rows, "rows")?)?;
    let v = serde_json::to_value(upstream::summarize(&rows))
        .map_err(|e| PyRuntimeError::new_err(format!("summary: {e}")))?;
    to_py(py, &v)
}

/// Write rows and their summary to `path` (.json or .csv, atomically) in the schema of
/// `robocluster evaluate --out`; returns the summary.
#[pyfunction]
fn write_results<'py>(
    py: Python<'py>,
    path: PathBuf,
    rows: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyAny>> {
    let rows = upstream::rows_from_json(to_json(rows, "rows")?)?;
    let summary = py.detach(|| upstream::write_results(&path, &rows))?;
    let v = serde_json::to_value(summary)
        .map_err(|e| PyRuntimeError::new_err(format!("summary: {e}")))?;
    to_py(py, &v)
}

/// The tuned static search of `robocluster tune-static`: `{"best", "trials", "passes"}`.
#[pyfunction]
#[pyo3(signature = (set=Some(1), battery_wh=Some(325.0), config=None, missions=200, seed=0, passes=3))]
fn tune_static<'py>(
    py: Python<'py>,
    set: Option<i64>,
    battery_wh: Option<f64>,
    config: Option<&Bound<'py, PyAny>>,
    missions: i64,
    seed: u64,
    passes: i64,
) -> PyResult<Bound<'py, PyAny>> {
    let settings = upstream::settings(set, battery_wh, &config_source(config)?)?;
    let missions = usize::try_from(missions)
        .ok()
        .filter(|m| (1..=100_000).contains(m))
        .ok_or_else(|| {
            PyValueError::new_err(format!("missions must be 1 to 100000, got {missions}"))
        })?;
    let passes = usize::try_from(passes)
        .ok()
        .filter(|p| (1..=100).contains(p))
        .ok_or_else(|| PyValueError::new_err(format!("passes must be 1 to 100, got {passes}")))?;
    let r = py.detach(|| upstream::tune_static(&settings, missions, seed, passes))?;
    let v = serde_json::to_value(r).map_err(|e| PyRuntimeError::new_err(format!("search: {e}")))?;
    to_py(py, &v)
}

/// The native module.
#[pymodule]
#[pyo3(name = "_core")]
fn core_module(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyEnv>()?;
    m.add_class::<PyVecEnv>()?;
    m.add_function(wrap_pyfunction!(py_check_action, m)?)?;
    m.add_function(wrap_pyfunction!(derive_seed, m)?)?;
    m.add_function(wrap_pyfunction!(wilson95, m)?)?;
    m.add_function(wrap_pyfunction!(summarize, m)?)?;
    m.add_function(wrap_pyfunction!(write_results, m)?)?;
    m.add_function(wrap_pyfunction!(tune_static, m)?)?;
    m.add("STATE_LEN", STATE_LEN)?;
    m.add("SUB_ACTIONS", SUB_ACTIONS.to_vec())?;
    m.add("MARKET_ACTION", upstream::market_action().to_vec())?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
