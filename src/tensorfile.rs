//! Named f32 tensors in safetensors files: the model format shared with the
//! reference PyTorch code (tensor names are its `state_dict` keys, SPEC
//! section 4). Written atomically; validated on read.

use anyhow::{Context, Result, bail};
use safetensors::{Dtype, SafeTensors, tensor::TensorView};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use crate::io::write_atomic;

/// One named tensor, row-major f32.
#[derive(Debug, Clone, PartialEq)]
pub struct Tensor {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// A file's tensors by name, and its string metadata.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TensorFile {
    pub tensors: BTreeMap<String, Tensor>,
    pub metadata: BTreeMap<String, String>,
}

impl TensorFile {
    /// Add a tensor (its data must have the shape's element count).
    pub fn insert(&mut self, name: impl Into<String>, shape: &[usize], data: &[f32]) {
        debug_assert_eq!(shape.iter().product::<usize>(), data.len());
        self.tensors.insert(
            name.into(),
            Tensor {
                shape: shape.to_vec(),
                data: data.to_vec(),
            },
        );
    }

    /// The tensor `name` with exactly `shape`, or an error saying what the
    /// file has instead.
    pub fn get(&self, name: &str, shape: &[usize]) -> Result<&[f32]> {
        let Some(t) = self.tensors.get(name) else {
            bail!("tensor `{name}` is missing");
        };
        if t.shape != shape {
            bail!(
                "tensor `{name}` has shape {:?}, the configured model needs {:?}",
                t.shape,
                shape
            );
        }
        Ok(&t.data)
    }

    /// Metadata entry `key`, or an error naming it.
    pub fn meta(&self, key: &str) -> Result<&str> {
        self.metadata
            .get(key)
            .map(String::as_str)
            .with_context(|| format!("metadata entry `{key}` is missing"))
    }

    /// Serialise to safetensors bytes.
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let bytes: Vec<(String, Vec<u8>, Vec<usize>)> = self
            .tensors
            .iter()
            .map(|(name, t)| {
                let b = t.data.iter().flat_map(|x| x.to_le_bytes()).collect();
                (name.clone(), b, t.shape.clone())
            })
            .collect();
        let views = bytes
            .iter()
            .map(|(name, b, shape)| {
                TensorView::new(Dtype::F32, shape.clone(), b).map(|v| (name.clone(), v))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let meta: HashMap<String, String> = self.metadata.clone().into_iter().collect();
        canonical_header(safetensors::serialize(views, Some(meta))?)
    }

    /// Parse safetensors bytes; every tensor must be f32.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self> {
        let st = SafeTensors::deserialize(bytes).context("not a valid safetensors file")?;
        let (_, header) =
            SafeTensors::read_metadata(bytes).context("not a valid safetensors file")?;
        let mut out = TensorFile::default();
        if let Some(m) = header.metadata() {
            out.metadata = m.clone().into_iter().collect();
        }
        for (name, view) in st.iter() {
            if view.dtype() != Dtype::F32 {
                bail!(
                    "tensor `{name}` has dtype {:?}; only F32 is supported",
                    view.dtype()
                );
            }
            let data = view
                .data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            out.tensors.insert(
                name.to_string(),
                Tensor {
                    shape: view.shape().to_vec(),
                    data,
                },
            );
        }
        Ok(out)
    }

    /// Write atomically.
    pub fn save(&self, path: &Path) -> Result<()> {
        write_atomic(path, &self.to_bytes()?)
    }

    /// Read and parse; errors name the file.
    pub fn load(path: &Path) -> Result<Self> {
        let bytes =
            std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
        Self::from_bytes(&bytes).with_context(|| format!("in {}", path.display()))
    }
}

/// Rewrite a safetensors header with its JSON keys sorted, so the same
/// tensors and metadata always give the same bytes (safetensors writes the
/// metadata map in hash order). The data section is untouched; the header
/// is padded with spaces to a multiple of 8 bytes, as the format requires.
fn canonical_header(bytes: Vec<u8>) -> Result<Vec<u8>> {
    let n = u64::from_le_bytes(bytes[..8].try_into()?) as usize;
    // serde_json's default map is ordered by key.
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n])?;
    let mut text = serde_json::to_vec(&header)?;
    while text.len() % 8 != 0 {
        text.push(b' ');
    }
    let mut out = Vec::with_capacity(8 + text.len() + bytes.len() - 8 - n);
    out.extend_from_slice(&(text.len() as u64).to_le_bytes());
    out.extend_from_slice(&text);
    out.extend_from_slice(&bytes[8 + n..]);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_validation() {
        let mut f = TensorFile::default();
        f.insert(
            "0.fc_layer.weight",
            &[2, 3],
            &[1.0, -2.0, 3.5, 0.0, 1e-30, f32::MAX],
        );
        f.insert("0.fc_layer.bias", &[2], &[0.25, -0.5]);
        f.metadata.insert("algorithm".into(), "ia2c".into());
        let bytes = f.to_bytes().unwrap();
        // Deterministic bytes whatever the hash order of the metadata map.
        f.metadata.insert("zeta".into(), "1".into());
        f.metadata.insert("alpha".into(), "2".into());
        let twice = (f.to_bytes().unwrap(), f.to_bytes().unwrap());
        assert_eq!(twice.0, twice.1);
        f.metadata.remove("zeta");
        f.metadata.remove("alpha");
        let g = TensorFile::from_bytes(&bytes).unwrap();
        assert_eq!(g, f);
        assert_eq!(g.get("0.fc_layer.bias", &[2]).unwrap(), &[0.25, -0.5]);
        assert!(
            g.get("0.fc_layer.bias", &[3])
                .unwrap_err()
                .to_string()
                .contains("[2]")
        );
        assert!(
            g.get("1.fc_layer.bias", &[2])
                .unwrap_err()
                .to_string()
                .contains("missing")
        );
        assert_eq!(g.meta("algorithm").unwrap(), "ia2c");
        // Truncated or garbage bytes are errors, not panics.
        for cut in [0, 7, 8, bytes.len() / 2, bytes.len() - 1] {
            assert!(TensorFile::from_bytes(&bytes[..cut]).is_err());
        }
        assert!(TensorFile::from_bytes(b"not a model at all").is_err());
    }
}
