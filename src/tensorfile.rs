//! Named f32 tensors in safetensors files: the model format shared with the
//! reference PyTorch code (tensor names are its `state_dict` keys, docs/model.md
//! section 4). Written atomically; validated on read.
//!
//! Integrity: every file we write carries, in its metadata (so PyTorch
//! still loads it), `checksum` = the CRC-32 of its whole content (every
//! other metadata entry, every tensor's name, shape and data), verified on
//! read; a file that names a format version above 1 must carry it. Files
//! without one (ours before version 2, or saved by PyTorch) still load.

use anyhow::{Context, Result, bail};
use safetensors::{Dtype, SafeTensors, tensor::TensorView};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use crate::io::write_atomic;

/// The metadata entry holding the content checksum.
const CHECKSUM_KEY: &str = "checksum";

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

    /// The CRC-32 of everything in the file but the `checksum` entry.
    pub fn content_checksum(&self) -> u32 {
        let mut h = crc32fast::Hasher::new();
        for (k, v) in self.metadata.iter().filter(|(k, _)| *k != CHECKSUM_KEY) {
            h.update(&(k.len() as u64).to_le_bytes());
            h.update(k.as_bytes());
            h.update(&(v.len() as u64).to_le_bytes());
            h.update(v.as_bytes());
        }
        for (name, t) in &self.tensors {
            h.update(&(name.len() as u64).to_le_bytes());
            h.update(name.as_bytes());
            h.update(&(t.shape.len() as u64).to_le_bytes());
            for &d in &t.shape {
                h.update(&(d as u64).to_le_bytes());
            }
            // The values' little-endian bytes, a block at a time: one
            // hasher call per 4 KiB instead of one per value (the same
            // bytes, so the same checksum).
            let mut buf = [0u8; 4096];
            for chunk in t.data.chunks(buf.len() / 4) {
                for (b, x) in buf.chunks_exact_mut(4).zip(chunk) {
                    b.copy_from_slice(&x.to_le_bytes());
                }
                h.update(&buf[..chunk.len() * 4]);
            }
        }
        h.finalize()
    }

    /// Check the stored checksum (see the module docs).
    fn verify(&self) -> Result<()> {
        match self.metadata.get(CHECKSUM_KEY) {
            Some(stored) => {
                let want = format!("crc32:{:08x}", self.content_checksum());
                if *stored != want {
                    bail!(
                        "the file is corrupt: its checksum is {stored}, its content gives {want}"
                    );
                }
            }
            None => {
                let versioned = self
                    .metadata
                    .get("version")
                    .is_some_and(|v| v.parse::<u32>().map_or(true, |v| v > 1));
                if self.metadata.contains_key("format") && versioned {
                    bail!(
                        "the file is corrupt: it names format version 2 or later but has no checksum"
                    );
                }
            }
        }
        Ok(())
    }

    /// Every tensor value must be finite; the error names the tensor.
    pub fn check_finite(&self) -> Result<()> {
        for (name, t) in &self.tensors {
            if let Some(k) = t.data.iter().position(|x| !x.is_finite()) {
                bail!(
                    "tensor `{name}` holds a non-finite value ({}) at element {k}: the file is damaged or the run diverged",
                    t.data[k]
                );
            }
        }
        Ok(())
    }

    /// Serialise to safetensors bytes, with the content checksum.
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
        let mut meta: HashMap<String, String> = self.metadata.clone().into_iter().collect();
        meta.insert(
            CHECKSUM_KEY.into(),
            format!("crc32:{:08x}", self.content_checksum()),
        );
        canonical_header(safetensors::serialize(views, Some(meta))?)
    }

    /// Parse safetensors bytes (every tensor must be f32) and verify the
    /// checksum; the `checksum` entry is not kept in [`TensorFile::metadata`].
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
        out.verify()?;
        out.metadata.remove(CHECKSUM_KEY);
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
    let n = u64::from_le_bytes(
        bytes
            .get(..8)
            .context("short safetensors output")?
            .try_into()?,
    ) as usize;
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

    #[test]
    fn every_byte_flip_is_detected() {
        let mut f = TensorFile::default();
        f.insert(
            "a.weight",
            &[3, 4],
            &(0..12).map(|k| k as f32 * 0.37 - 1.0).collect::<Vec<_>>(),
        );
        f.insert("b.bias", &[5], &[0.5, -0.25, 0.0, 1e-3, 7.0]);
        f.metadata.insert("format".into(), "macacc-model".into());
        f.metadata.insert("version".into(), "2".into());
        f.metadata.insert("algorithm".into(), "ia2c".into());
        let bytes = f.to_bytes().unwrap();
        assert_eq!(TensorFile::from_bytes(&bytes).unwrap(), f);
        // Every position, three different replacement bytes each.
        let mut undetected = Vec::new();
        for pos in 0..bytes.len() {
            for delta in [1u8, 0x20, 0x80] {
                let mut b = bytes.clone();
                b[pos] ^= delta;
                if TensorFile::from_bytes(&b).is_ok_and(|g| g == f) {
                    continue; // the flip did not change the content (JSON padding)
                }
                if TensorFile::from_bytes(&b).is_ok() {
                    undetected.push((pos, delta));
                }
            }
        }
        assert!(undetected.is_empty(), "undetected flips at {undetected:?}");
        // An old-style file without a checksum still loads; one that claims
        // version 2 without a checksum does not.
        let mut old = f.clone();
        old.metadata.insert("version".into(), "1".into());
        let mut plain = old.to_bytes().unwrap();
        strip_checksum(&mut plain);
        assert!(TensorFile::from_bytes(&plain).is_ok());
        let mut v2 = bytes.clone();
        strip_checksum(&mut v2);
        assert!(
            TensorFile::from_bytes(&v2)
                .unwrap_err()
                .to_string()
                .contains("no checksum")
        );
    }

    /// Rename the checksum key in place (same length), as a file without one.
    fn strip_checksum(bytes: &mut [u8]) {
        let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        let header = std::str::from_utf8(&bytes[8..8 + n])
            .unwrap()
            .replace("\"checksum\"", "\"zzzzzzzz\"");
        bytes[8..8 + n].copy_from_slice(header.as_bytes());
    }

    /// The checksum's definition written out by hand: CRC-32 of each
    /// metadata pair and tensor as (length, bytes) fields, the values
    /// little-endian, here over 2500 values (past the hasher's 1024-value
    /// blocks, with a partial last one).
    #[test]
    fn the_checksum_is_the_crc_of_the_documented_byte_stream() {
        let mut f = TensorFile::default();
        f.metadata.insert("algorithm".into(), "macacc".into());
        let data: Vec<f32> = (0..2500).map(|i| i as f32 * 0.37 - 100.0).collect();
        f.insert("w", &[50, 50], &data);
        let mut stream = Vec::new();
        let (k, v) = ("algorithm", "macacc");
        stream.extend_from_slice(&(k.len() as u64).to_le_bytes());
        stream.extend_from_slice(k.as_bytes());
        stream.extend_from_slice(&(v.len() as u64).to_le_bytes());
        stream.extend_from_slice(v.as_bytes());
        stream.extend_from_slice(&1u64.to_le_bytes());
        stream.extend_from_slice(b"w");
        stream.extend_from_slice(&2u64.to_le_bytes());
        stream.extend_from_slice(&50u64.to_le_bytes());
        stream.extend_from_slice(&50u64.to_le_bytes());
        for x in &data {
            stream.extend_from_slice(&x.to_le_bytes());
        }
        assert_eq!(f.content_checksum(), crc32fast::hash(&stream));
    }

    #[test]
    fn non_finite_values_are_named() {
        let mut f = TensorFile::default();
        f.insert("w", &[2], &[1.0, f32::NAN]);
        let e = f.check_finite().unwrap_err().to_string();
        assert!(e.contains("`w`") && e.contains("element 1"), "{e}");
    }
}
