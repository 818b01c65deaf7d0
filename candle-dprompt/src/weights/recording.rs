//! A `SimpleBackend` wrapper that records every `(name, shape)` a module asks for, so golden-key
//! tests can compare the variables a model requests with the official state_dict rows
//! (`tests/data/reference/state_dict_nyu.tsv`), whatever backend actually serves them.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::{Arc, Mutex, MutexGuard};

use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;

/// What a [`RecordingBackend`] saw.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Requests {
    /// Every requested name with the first shape it was requested at (for `get_unchecked`:
    /// the shape of the tensor served, when one was).
    pub shapes: BTreeMap<String, Vec<usize>>,
    /// How many times each name was requested (shared weights, or a bug, when above 1).
    pub counts: BTreeMap<String, usize>,
    /// Later requests of a name at a shape other than its first: `(name, first, later)`.
    pub conflicts: Vec<(String, Vec<usize>, Vec<usize>)>,
    /// Names asked about through `contains_tensor` (probes for optional parameters).
    pub probes: BTreeSet<String>,
}

/// A cloneable handle on the requests recorded by a [`RecordingBackend`]; it stays valid after
/// the backend has moved into a `VarBuilder`.
#[derive(Debug, Clone, Default)]
pub struct RequestLog(Arc<Mutex<Requests>>);

impl RequestLog {
    fn lock(&self) -> MutexGuard<'_, Requests> {
        // A panic while recording leaves the map consistent (single inserts): keep using it.
        self.0.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// A copy of everything recorded so far.
    pub fn requests(&self) -> Requests {
        self.lock().clone()
    }

    /// The requested names with their (first) shapes.
    pub fn shapes(&self) -> BTreeMap<String, Vec<usize>> {
        self.lock().shapes.clone()
    }

    /// Number of distinct names requested.
    pub fn len(&self) -> usize {
        self.lock().shapes.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Forgets everything recorded.
    pub fn clear(&self) {
        *self.lock() = Requests::default();
    }

    fn record(&self, name: &str, shape: &[usize]) {
        let mut r = self.lock();
        *r.counts.entry(name.to_string()).or_insert(0) += 1;
        match r.shapes.get(name) {
            Some(first) if first.as_slice() != shape => {
                let first = first.clone();
                r.conflicts.push((name.to_string(), first, shape.to_vec()));
            }
            Some(_) => {}
            None => {
                r.shapes.insert(name.to_string(), shape.to_vec());
            }
        }
    }

    fn probe(&self, name: &str) {
        self.lock().probes.insert(name.to_string());
    }
}

/// Wraps any `SimpleBackend` and records each request before forwarding it (a request that
/// the inner backend then fails is recorded too: the module asked for it).
pub struct RecordingBackend<'a> {
    inner: Box<dyn SimpleBackend + 'a>,
    log: RequestLog,
}

impl<'a> RecordingBackend<'a> {
    /// Wraps `inner`; returns the backend and the handle to read the log later.
    pub fn new(inner: impl SimpleBackend + 'a) -> (Self, RequestLog) {
        Self::from_boxed(Box::new(inner))
    }

    /// Wraps an already boxed backend.
    pub fn from_boxed(inner: Box<dyn SimpleBackend + 'a>) -> (Self, RequestLog) {
        let log = RequestLog::default();
        (
            Self {
                inner,
                log: log.clone(),
            },
            log,
        )
    }

    /// The log handle.
    pub fn log(&self) -> RequestLog {
        self.log.clone()
    }

    /// A `VarBuilder` over `inner` that records into the returned log.
    pub fn var_builder(
        inner: impl SimpleBackend + 'a,
        dtype: DType,
        dev: &Device,
    ) -> (candle_nn::VarBuilder<'a>, RequestLog) {
        let (backend, log) = Self::new(inner);
        (
            candle_nn::VarBuilder::from_backend(Box::new(backend), dtype, dev.clone()),
            log,
        )
    }
}

impl SimpleBackend for RecordingBackend<'_> {
    fn get(
        &self,
        s: Shape,
        name: &str,
        h: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        self.log.record(name, s.dims());
        self.inner.get(s, name, h, dtype, dev)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let t = self.inner.get_unchecked(name, dtype, dev);
        match &t {
            Ok(t) => self.log.record(name, t.dims()),
            // Shape unknown: record the name with an empty shape rather than lose it.
            Err(_) => self.log.record(name, &[]),
        }
        t
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.log.probe(name);
        self.inner.contains_tensor(name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::weights::procedural::ProceduralWeights;
    use std::collections::HashMap;

    #[test]
    fn records_names_shapes_conflicts_and_probes() -> candle_core::Result<()> {
        let (vb, log) = RecordingBackend::var_builder(
            ProceduralWeights::fixtures(1001),
            DType::F32,
            &Device::Cpu,
        );
        assert!(log.is_empty());
        let conv = vb.pp("conv1_dep").pp(0);
        conv.get((64, 1, 3, 3), "weight")?;
        conv.get(64, "bias")?;
        conv.get(64, "bias")?;
        let _ = conv.get(32, "bias")?; // a conflicting shape is served and recorded
        assert!(vb.contains_tensor("maybe.bias"));
        assert!(vb.get_unchecked("no.shape").is_err());
        let r = log.requests();
        assert_eq!(
            r.shapes,
            BTreeMap::from([
                ("conv1_dep.0.weight".to_string(), vec![64, 1, 3, 3]),
                ("conv1_dep.0.bias".to_string(), vec![64]),
                ("no.shape".to_string(), vec![]),
            ])
        );
        assert_eq!(r.counts["conv1_dep.0.bias"], 3);
        assert_eq!(
            r.conflicts,
            vec![("conv1_dep.0.bias".to_string(), vec![64], vec![32])]
        );
        assert_eq!(r.probes, BTreeSet::from(["maybe.bias".to_string()]));
        log.clear();
        assert!(log.is_empty());
        Ok(())
    }

    #[test]
    fn wraps_any_backend() -> candle_core::Result<()> {
        let mut map = HashMap::new();
        map.insert(
            "a.weight".to_string(),
            Tensor::zeros((2, 3), DType::F32, &Device::Cpu)?,
        );
        let (vb, log) = RecordingBackend::var_builder(map, DType::F32, &Device::Cpu);
        vb.get((2, 3), "a.weight")?;
        assert!(vb.get((2, 3), "missing").is_err());
        assert_eq!(vb.get_unchecked("a.weight")?.dims(), &[2, 3]);
        let shapes = log.shapes();
        assert_eq!(shapes["a.weight"], vec![2, 3]);
        assert_eq!(shapes["missing"], vec![2, 3]);
        assert!(log.requests().conflicts.is_empty());
        Ok(())
    }
}
