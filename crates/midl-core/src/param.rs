//! Named parameters and their gradients, kept outside the tape.
//!
//! A [`ParamStore`] owns every trainable matrix of a model under a dotted name
//! (`dynamics.0.layer1.weight`), in insertion order. The tape reads values from it and writes
//! gradients back into it ([`crate::Tape::backward`]); optimisers, EMA updates and checkpoints
//! work on stores alone.

use std::collections::HashMap;

use faer::Mat;

use crate::Float;

/// Index of a parameter in its [`ParamStore`]. Cheap to copy; valid only for the store (or a
/// store of the same layout) that issued it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct ParamId(pub(crate) usize);

impl ParamId {
    /// Position of the parameter in insertion order.
    pub fn index(self) -> usize {
        self.0
    }
}

/// Named parameter matrices with one gradient matrix each, in insertion order.
#[derive(Clone, Debug, Default)]
pub struct ParamStore<T> {
    names: Vec<String>,
    values: Vec<Mat<T>>,
    grads: Vec<Mat<T>>,
    index: HashMap<String, usize>,
}

impl<T: Float> ParamStore<T> {
    /// An empty store.
    pub fn new() -> Self {
        Self {
            names: Vec::new(),
            values: Vec::new(),
            grads: Vec::new(),
            index: HashMap::new(),
        }
    }

    /// Adds a parameter under `name` with its initial value; its gradient starts at zero.
    ///
    /// Panics if `name` is already taken: two layers sharing a name is a programming error.
    #[track_caller]
    pub fn add(&mut self, name: impl Into<String>, value: Mat<T>) -> ParamId {
        let name = name.into();
        assert!(
            !self.index.contains_key(&name),
            "parameter name `{name}` is used twice"
        );
        let id = self.values.len();
        self.grads.push(Mat::zeros(value.nrows(), value.ncols()));
        self.values.push(value);
        self.index.insert(name.clone(), id);
        self.names.push(name);
        ParamId(id)
    }

    /// Number of parameter matrices.
    pub fn len(&self) -> usize {
        self.values.len()
    }

    /// Whether the store holds no parameter.
    pub fn is_empty(&self) -> bool {
        self.values.is_empty()
    }

    /// Total number of scalars over all parameters.
    pub fn num_scalars(&self) -> usize {
        self.values.iter().map(|v| v.nrows() * v.ncols()).sum()
    }

    /// The id of the parameter called `name`, if any.
    pub fn id(&self, name: &str) -> Option<ParamId> {
        self.index.get(name).map(|&i| ParamId(i))
    }

    /// All ids, in insertion order.
    pub fn ids(&self) -> impl ExactSizeIterator<Item = ParamId> + '_ {
        (0..self.values.len()).map(ParamId)
    }

    /// The name of a parameter.
    pub fn name(&self, id: ParamId) -> &str {
        &self.names[id.0]
    }

    /// The current value of a parameter.
    pub fn value(&self, id: ParamId) -> &Mat<T> {
        &self.values[id.0]
    }

    /// The value of a parameter, mutably (for initialisers, optimisers, loading).
    pub fn value_mut(&mut self, id: ParamId) -> &mut Mat<T> {
        &mut self.values[id.0]
    }

    /// The accumulated gradient of a parameter.
    pub fn grad(&self, id: ParamId) -> &Mat<T> {
        &self.grads[id.0]
    }

    /// The gradient of a parameter, mutably.
    pub fn grad_mut(&mut self, id: ParamId) -> &mut Mat<T> {
        &mut self.grads[id.0]
    }

    /// Value and gradient of one parameter at once (what an optimiser step needs).
    pub fn value_and_grad_mut(&mut self, id: ParamId) -> (&mut Mat<T>, &mut Mat<T>) {
        (&mut self.values[id.0], &mut self.grads[id.0])
    }

    /// Sets every gradient to zero, keeping the allocations.
    pub fn zero_grads(&mut self) {
        for g in &mut self.grads {
            g.fill(T::ZERO);
        }
    }

    /// Whether `other` has the same names and shapes in the same order (what EMA updates and
    /// checkpoint loading require).
    pub fn same_layout(&self, other: &ParamStore<T>) -> bool {
        self.names == other.names
            && self
                .values
                .iter()
                .zip(&other.values)
                .all(|(a, b)| a.nrows() == b.nrows() && a.ncols() == b.ncols())
    }

    /// Copies every value from `other`, which must have the same layout.
    #[track_caller]
    pub fn copy_values_from(&mut self, other: &ParamStore<T>) {
        assert!(self.same_layout(other), "parameter stores differ in layout");
        for (a, b) in self.values.iter_mut().zip(&other.values) {
            a.copy_from(b);
        }
    }
}
