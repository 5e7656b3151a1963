//! A team's model as a safetensors file whose tensor names and shapes are
//! the reference PyTorch `state_dict` keys (docs/model.md section 4), so models move
//! between the two implementations. Our own files carry metadata (format,
//! algorithm, platoon size); a converted reference model without it is
//! accepted when every name and shape fits.

use anyhow::{Result, bail};
use std::path::Path;

use crate::algo::Algorithm;
use crate::nn::ParamLayout;
use crate::tensorfile::TensorFile;

/// Metadata value of `format` in model files.
pub const MODEL_FORMAT: &str = "macacc-model";
/// Version of the model file layout (2: with the content checksum; files
/// of version 1 still load).
pub const MODEL_VERSION: &str = "2";

/// Put every agent's tensors into `file`, names prefixed by `prefix` (empty
/// in model files; `model.` and `optimizer.` in checkpoints).
pub fn insert_tensors(
    file: &mut TensorFile,
    prefix: &str,
    nets: &[&ParamLayout],
    values: &[&[f32]],
) {
    for (net, v) in nets.iter().zip(values) {
        for spec in net.tensors() {
            file.insert(
                format!("{prefix}{}", spec.name),
                &spec.shape,
                &v[spec.range()],
            );
        }
    }
}

/// Read every agent's tensors (prefixed by `prefix`) from `file`, checking
/// names and shapes against the configured networks.
pub fn extract_tensors(
    file: &TensorFile,
    prefix: &str,
    nets: &[&ParamLayout],
) -> Result<Vec<Vec<f32>>> {
    let mut out = Vec::with_capacity(nets.len());
    let mut used = 0;
    for net in nets {
        let mut v = net.zeros::<f32>();
        for spec in net.tensors() {
            let name = format!("{prefix}{}", spec.name);
            let data = file.get(&name, &spec.shape)?;
            if let Some(k) = data.iter().position(|x| !x.is_finite()) {
                bail!(
                    "tensor `{name}` holds a non-finite value ({}) at element {k}: the file is damaged or the run diverged",
                    data[k]
                );
            }
            v[spec.range()].copy_from_slice(data);
            used += 1;
        }
        out.push(v);
    }
    // Every tensor under the prefix must belong to the configured model.
    let total = file
        .tensors
        .keys()
        .filter(|k| k.starts_with(prefix))
        .count();
    if total != used {
        let extra: Vec<&String> = file
            .tensors
            .keys()
            .filter_map(|k| k.strip_prefix(prefix).map(|name| (k, name)))
            .filter(|(_, name)| !nets.iter().any(|n| n.get(name).is_some()))
            .map(|(k, _)| k)
            .take(3)
            .collect();
        bail!(
            "the file has {total} tensors where the configured {}-agent model has {used} (not in the model: {extra:?})",
            nets.len()
        );
    }
    Ok(out)
}

/// Save a team's model.
pub fn save_model(
    path: &Path,
    algorithm: Algorithm,
    nets: &[&ParamLayout],
    params: &[&[f32]],
) -> Result<()> {
    let mut f = TensorFile::default();
    insert_tensors(&mut f, "", nets, params);
    f.metadata.insert("format".into(), MODEL_FORMAT.into());
    f.metadata.insert("version".into(), MODEL_VERSION.into());
    f.metadata
        .insert("algorithm".into(), algorithm.name().into());
    f.metadata.insert("agents".into(), nets.len().to_string());
    f.save(path)
}

/// Load a team's model for the configured networks.
pub fn load_model(
    path: &Path,
    algorithm: Algorithm,
    nets: &[&ParamLayout],
) -> Result<Vec<Vec<f32>>> {
    let f = TensorFile::load(path)?;
    check_algorithm(&f, algorithm, path)?;
    extract_tensors(&f, "", nets).map_err(|e| anyhow::anyhow!("in {}: {e}", path.display()))
}

/// Reject a file written for another algorithm.
pub fn check_algorithm(f: &TensorFile, algorithm: Algorithm, path: &Path) -> Result<()> {
    if let Some(a) = f.metadata.get("algorithm")
        && a != algorithm.name()
    {
        bail!(
            "{} was written by algorithm `{a}`, not `{}`",
            path.display(),
            algorithm.name()
        );
    }
    Ok(())
}
