//! What a vision model must look like: its inputs and outputs as the pipeline feeds and reads
//! them. Owned by the pure side; [`crate::inference`] checks model files against it.

use std::fmt;
use std::path::PathBuf;

/// One dimension of a described tensor.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dim {
    /// Exactly this size. The model may declare it dynamic; then the value is checked at run time.
    Fixed(usize),
    /// Any size (outputs only): the caller reads the size from the result.
    Any,
}

impl fmt::Display for Dim {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Fixed(n) => write!(f, "{n}"),
            Self::Any => f.write_str("?"),
        }
    }
}

/// A float32 tensor a model takes or gives.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TensorDesc {
    pub name: String,
    pub dims: Vec<Dim>,
}

impl TensorDesc {
    pub fn new(name: impl Into<String>, dims: &[Dim]) -> Self {
        Self { name: name.into(), dims: dims.to_vec() }
    }

    /// A tensor whose dims are all fixed.
    pub fn fixed(name: impl Into<String>, dims: &[usize]) -> Self {
        Self { name: name.into(), dims: dims.iter().map(|&d| Dim::Fixed(d)).collect() }
    }

    /// The dims when all are fixed.
    pub fn fixed_dims(&self) -> Option<Vec<usize>> {
        self.dims.iter().map(|d| if let Dim::Fixed(n) = d { Some(*n) } else { None }).collect()
    }
}

/// What a model file must look like. `role` names it in errors (e.g. `keypoints`, which is also
/// its config table `vision.models.keypoints`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ModelDesc {
    pub role: String,
    pub file: PathBuf,
    /// Every input the model takes, in the order the model's `run` receives them.
    pub inputs: Vec<TensorDesc>,
    /// The outputs that are read, in the order its `output` indexes them. The model may
    /// have more; they are not computed.
    pub outputs: Vec<TensorDesc>,
}
