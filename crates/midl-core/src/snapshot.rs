//! [`Snapshot`]: the learned state of a component by name, for checkpoints. Parameters and
//! optimiser moments are named tensors, step counts and other integers are named counters, so
//! that a part that grows a field adds a name rather than shifting a position, and a missing or
//! misshapen entry is refused naming it.
//!
//! ```
//! use midl_core::optim::{Adam, AdamConfig};
//! use midl_core::snapshot::Snapshot;
//! use midl_core::{Mat, ParamStore};
//!
//! let mut store = ParamStore::<f32>::new();
//! store.add("w", Mat::from_fn(2, 3, |i, j| (i + j) as f32));
//! let adam = Adam::new(&store, AdamConfig::default());
//! let mut snap = Snapshot::new();
//! snap.put_store("net", &store);
//! snap.put_adam("net_opt", &adam, &store);
//! snap.put_counter("updates", 7);
//!
//! let mut back = ParamStore::<f32>::new();
//! back.add("w", Mat::zeros(2, 3));
//! let mut adam2 = Adam::new(&back, AdamConfig::default());
//! snap.take_store("net", &mut back)?;
//! snap.take_adam("net_opt", &mut adam2, &back)?;
//! assert_eq!(snap.take_counter("updates")?, 7);
//! snap.finish()?;
//! assert_eq!(back.value(back.id("w").unwrap()), store.value(store.id("w").unwrap()));
//! # Ok::<(), midl_core::snapshot::SnapshotError>(())
//! ```

use std::collections::BTreeMap;

use crate::checkpoint::Tensors;
use crate::optim::Adam;
use crate::{Mat, ParamStore};

/// Why a [`Snapshot`] could not be restored: one sentence naming the entry.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct SnapshotError(pub String);

/// Named `f32` tensors and named `u64` counters; see the [module docs](self).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Snapshot {
    /// Every tensor by name.
    pub tensors: Tensors<f32>,
    /// Every counter by name.
    pub counters: BTreeMap<String, u64>,
}

impl Snapshot {
    /// An empty snapshot.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds `m` as `name`.
    ///
    /// # Panics
    /// If `name` is already there (a programming error: two parts chose the same name).
    #[track_caller]
    pub fn put(&mut self, name: impl Into<String>, m: Mat<f32>) {
        let name = name.into();
        assert!(
            !self.tensors.contains_key(&name),
            "Snapshot: tensor `{name}` added twice"
        );
        self.tensors.insert(name, m);
    }

    /// Adds a counter.
    ///
    /// # Panics
    /// If `name` is already there.
    #[track_caller]
    pub fn put_counter(&mut self, name: impl Into<String>, value: u64) {
        let name = name.into();
        assert!(
            !self.counters.contains_key(&name),
            "Snapshot: counter `{name}` added twice"
        );
        self.counters.insert(name, value);
    }

    /// Adds every parameter of `store` as `prefix.{name}`.
    pub fn put_store(&mut self, prefix: &str, store: &ParamStore<f32>) {
        for id in store.ids() {
            self.put(
                format!("{prefix}.{}", store.name(id)),
                store.value(id).clone(),
            );
        }
    }

    /// Adds `adam`'s moments (as [`Adam::export_state`] names them, under `prefix.`) and its
    /// step count (`prefix.step`); `params` is the store it updates.
    pub fn put_adam(&mut self, prefix: &str, adam: &Adam<f32>, params: &ParamStore<f32>) {
        self.put_store(prefix, &adam.export_state(params));
        self.put_counter(format!("{prefix}.step"), adam.step_count());
    }

    /// Takes out the tensor `name`, which must have `shape`.
    ///
    /// # Errors
    /// If it is missing or has another shape.
    pub fn take(&mut self, name: &str, shape: (usize, usize)) -> Result<Mat<f32>, SnapshotError> {
        let m = self
            .tensors
            .remove(name)
            .ok_or_else(|| SnapshotError(format!("tensor `{name}` is missing")))?;
        if (m.nrows(), m.ncols()) != shape {
            return Err(SnapshotError(format!(
                "tensor `{name}` is {}x{}, this run's is {}x{}",
                m.nrows(),
                m.ncols(),
                shape.0,
                shape.1
            )));
        }
        Ok(m)
    }

    /// Takes out the counter `name`.
    ///
    /// # Errors
    /// If it is missing.
    pub fn take_counter(&mut self, name: &str) -> Result<u64, SnapshotError> {
        self.counters
            .remove(name)
            .ok_or_else(|| SnapshotError(format!("counter `{name}` is missing")))
    }

    /// Restores every parameter of `store` from `prefix.{name}`.
    ///
    /// # Errors
    /// As [`take`](Self::take), naming the first tensor that is missing or misshapen.
    pub fn take_store(
        &mut self,
        prefix: &str,
        store: &mut ParamStore<f32>,
    ) -> Result<(), SnapshotError> {
        let ids: Vec<_> = store.ids().collect();
        for id in ids {
            let v = store.value(id);
            let name = format!("{prefix}.{}", store.name(id));
            *store.value_mut(id) = self.take(&name, (v.nrows(), v.ncols()))?;
        }
        Ok(())
    }

    /// Restores `adam`'s moments and step count as [`put_adam`](Self::put_adam) stored them.
    ///
    /// # Errors
    /// As [`take`](Self::take) and [`take_counter`](Self::take_counter).
    pub fn take_adam(
        &mut self,
        prefix: &str,
        adam: &mut Adam<f32>,
        params: &ParamStore<f32>,
    ) -> Result<(), SnapshotError> {
        let layout = adam.export_state(params);
        let mut state = ParamStore::new();
        for id in layout.ids() {
            let v = layout.value(id);
            let name = format!("{prefix}.{}", layout.name(id));
            state.add(layout.name(id), self.take(&name, (v.nrows(), v.ncols()))?);
        }
        let step = self.take_counter(&format!("{prefix}.step"))?;
        adam.import_state(params, &state, step);
        Ok(())
    }

    /// Moves every entry of `other` into this one, each name prefixed with `prefix.`.
    ///
    /// # Panics
    /// If a prefixed name is already there.
    pub fn absorb(&mut self, prefix: &str, other: Snapshot) {
        for (name, m) in other.tensors {
            self.put(format!("{prefix}.{name}"), m);
        }
        for (name, c) in other.counters {
            self.put_counter(format!("{prefix}.{name}"), c);
        }
    }

    /// Takes out every entry named `prefix.*`, without the prefix.
    pub fn split_off(&mut self, prefix: &str) -> Snapshot {
        let p = format!("{prefix}.");
        let take = |names: Vec<String>| names.into_iter().filter(|n| n.starts_with(&p));
        let tensor_names = take(self.tensors.keys().cloned().collect()).collect::<Vec<_>>();
        let counter_names = take(self.counters.keys().cloned().collect()).collect::<Vec<_>>();
        let mut out = Snapshot::new();
        for n in tensor_names {
            let m = self.tensors.remove(&n).expect("listed");
            out.tensors.insert(n[p.len()..].to_string(), m);
        }
        for n in counter_names {
            let c = self.counters.remove(&n).expect("listed");
            out.counters.insert(n[p.len()..].to_string(), c);
        }
        out
    }

    /// Checks that everything was taken out.
    ///
    /// # Errors
    /// Naming the first tensor or counter that belongs to no part of the restoring run.
    pub fn finish(self) -> Result<(), SnapshotError> {
        if let Some(name) = self.tensors.keys().next() {
            return Err(SnapshotError(format!(
                "tensor `{name}` belongs to no part of this run"
            )));
        }
        if let Some(name) = self.counters.keys().next() {
            return Err(SnapshotError(format!(
                "counter `{name}` belongs to no part of this run"
            )));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_misshapen_and_leftover_entries_are_named() {
        let mut store = ParamStore::<f32>::new();
        store.add("w", Mat::zeros(2, 2));
        let mut snap = Snapshot::new();
        snap.put("net.w", Mat::zeros(3, 2));
        let err = snap.clone().take_store("net", &mut store).unwrap_err();
        assert_eq!(err.0, "tensor `net.w` is 3x2, this run's is 2x2");
        let err = snap.clone().take_store("other", &mut store).unwrap_err();
        assert_eq!(err.0, "tensor `other.w` is missing");
        let err = snap.clone().finish().unwrap_err();
        assert_eq!(err.0, "tensor `net.w` belongs to no part of this run");
        assert_eq!(
            Snapshot::new().take_counter("step").unwrap_err().0,
            "counter `step` is missing"
        );
    }

    #[test]
    fn absorb_and_split_off_prefix_and_unprefix_every_entry() {
        let mut inner = Snapshot::new();
        inner.put("a", Mat::zeros(1, 1));
        inner.put_counter("n", 3);
        let mut outer = Snapshot::new();
        outer.put("b", Mat::zeros(1, 2));
        outer.absorb("model", inner.clone());
        assert!(outer.tensors.contains_key("model.a"));
        assert_eq!(outer.split_off("model"), inner);
        assert_eq!(outer.tensors.keys().collect::<Vec<_>>(), ["b"]);
    }
}
