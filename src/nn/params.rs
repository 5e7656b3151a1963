//! Flat parameter storage (docs/model.md section 4).
//!
//! Why flat: a network's parameters (and, in the same layout, its gradients
//! and optimizer state) are one contiguous `Vec<T>`, so RMSprop, gradient
//! clipping, the consensus step on the critic LSTM's sub-range (docs/model.md
//! section 6) and checkpoint export are plain slice loops. The layout records
//! each tensor's PyTorch `state_dict` key and shape so checkpoints can be
//! exchanged with the reference implementation.

use std::ops::Range;

/// One named tensor inside a flat parameter vector (row-major, PyTorch shape).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TensorSpec {
    /// PyTorch `state_dict` key, e.g. `0.lstm_layer.weight_ih`.
    pub name: String,
    /// PyTorch shape, e.g. `[256, 64]`.
    pub shape: Vec<usize>,
    /// Index of the first element in the flat vector.
    pub offset: usize,
}

impl TensorSpec {
    /// Number of elements (product of the shape; 1 for a scalar shape `[]`).
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }

    /// Element range of this tensor in the flat vector.
    pub fn range(&self) -> Range<usize> {
        self.offset..self.offset + self.numel()
    }
}

/// Ordered list of tensors laid out back to back in one flat vector.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct ParamLayout {
    tensors: Vec<TensorSpec>,
    len: usize,
}

impl ParamLayout {
    /// Empty layout.
    pub fn new() -> Self {
        Self::default()
    }

    /// Appends a tensor and returns its offset.
    ///
    /// # Panics
    /// If `name` is already present (two tensors with one checkpoint key
    /// would be a construction bug).
    pub fn add(&mut self, name: impl Into<String>, shape: &[usize]) -> usize {
        let name = name.into();
        assert!(self.get(&name).is_none(), "duplicate tensor name {name}");
        let offset = self.len;
        let spec = TensorSpec {
            name,
            shape: shape.to_vec(),
            offset,
        };
        self.len += spec.numel();
        self.tensors.push(spec);
        offset
    }

    /// Total number of elements.
    pub fn len(&self) -> usize {
        self.len
    }

    /// True when the layout holds no elements.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Tensors in layout order.
    pub fn tensors(&self) -> &[TensorSpec] {
        &self.tensors
    }

    /// Tensor by `state_dict` key.
    pub fn get(&self, name: &str) -> Option<&TensorSpec> {
        self.tensors.iter().find(|t| t.name == name)
    }

    /// Element range of a tensor by `state_dict` key.
    pub fn range(&self, name: &str) -> Option<Range<usize>> {
        self.get(name).map(TensorSpec::range)
    }

    /// A zero-filled vector of this layout's length (parameters, gradients or
    /// optimizer state).
    pub fn zeros<T: num_traits::Zero + Clone>(&self) -> Vec<T> {
        vec![T::zero(); self.len]
    }
}

/// 16 elements on a 64-byte boundary (one cache line for f32).
#[derive(Clone, Copy, Debug, PartialEq)]
#[repr(C, align(64))]
struct Line<T>([T; 16]);

/// A flat vector whose first element starts a cache line.
///
/// Why: the rollout's matrix-vector kernels stream the LSTM weights with
/// 32-byte loads; a `Vec<f32>` from the allocator typically starts 16 bytes
/// into a line, so half of those loads would straddle two lines (about 25%
/// slower). With an aligned base every tensor at an offset that is a
/// multiple of 16 (e.g. an LSTM after a 64-unit encoder) is line-aligned.
#[derive(Clone, Debug, PartialEq)]
pub struct AlignedVec<T> {
    lines: Vec<Line<T>>,
    len: usize,
}

/// Aligned f32 parameters.
pub type AlignedParams = AlignedVec<f32>;

impl<T: Copy + Default> AlignedVec<T> {
    /// A copy of `v`.
    pub fn from_slice(v: &[T]) -> Self {
        let mut lines = vec![Line([T::default(); 16]); v.len().div_ceil(16)];
        for (l, c) in lines.iter_mut().zip(v.chunks(16)) {
            l.0[..c.len()].copy_from_slice(c);
        }
        Self {
            lines,
            len: v.len(),
        }
    }
}

impl<T> std::ops::Deref for AlignedVec<T> {
    type Target = [T];
    #[inline]
    fn deref(&self) -> &[T] {
        // SAFETY: `lines` holds `lines.len() * 16 >= len` contiguous,
        // initialised elements (`Line` is `repr(C)` over `[T; 16]`).
        unsafe { std::slice::from_raw_parts(self.lines.as_ptr().cast::<T>(), self.len) }
    }
}

impl<T> std::ops::DerefMut for AlignedVec<T> {
    #[inline]
    fn deref_mut(&mut self) -> &mut [T] {
        // SAFETY: as in `deref`, with a unique borrow of `lines`.
        unsafe { std::slice::from_raw_parts_mut(self.lines.as_mut_ptr().cast::<T>(), self.len) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layout_offsets_and_lookup() {
        let mut l = ParamLayout::new();
        assert!(l.is_empty());
        assert_eq!(l.add("a.weight", &[3, 2]), 0);
        assert_eq!(l.add("a.bias", &[3]), 6);
        assert_eq!(l.add("s", &[]), 9);
        assert_eq!(l.len(), 10);
        assert_eq!(l.range("a.bias"), Some(6..9));
        assert_eq!(l.get("a.weight").map(|t| t.shape.clone()), Some(vec![3, 2]));
        assert!(l.get("missing").is_none());
        assert_eq!(l.tensors().len(), 3);
        assert_eq!(l.zeros::<f32>().len(), 10);
    }

    #[test]
    fn aligned_params_roundtrip() {
        for n in [0usize, 1, 15, 16, 17, 1000] {
            let v: Vec<f32> = (0..n).map(|i| i as f32 * 0.5).collect();
            let mut a = AlignedParams::from_slice(&v);
            assert_eq!(&a[..], &v[..]);
            assert_eq!(a.as_ptr() as usize % 64, 0);
            if n > 0 {
                a[n - 1] = -1.0;
                assert_eq!(a[n - 1], -1.0);
            }
            assert_eq!(a.clone(), a);
        }
    }

    #[test]
    #[should_panic(expected = "duplicate")]
    fn duplicate_name_panics() {
        let mut l = ParamLayout::new();
        l.add("x", &[1]);
        l.add("x", &[2]);
    }
}
