//! Safetensors I/O for encoder folders and imports: a file read into a name
//! -> tensor map, and written (with string metadata) from named tensors.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use anyhow::{Context, Result};
use tch::{Device, Kind, Tensor};

/// Reads a safetensors file into a name -> tensor map.
pub fn read_weights(path: &Path) -> Result<BTreeMap<String, Tensor>> {
    Ok(Tensor::read_safetensors(path).with_context(|| format!("cannot read {}", path.display()))?.into_iter().collect())
}

/// Raw bytes and dtype of one tensor, for the safetensors writer.
struct Bytes {
    dtype: safetensors::Dtype,
    shape: Vec<usize>,
    data: Vec<u8>,
}

impl safetensors::View for &Bytes {
    fn dtype(&self) -> safetensors::Dtype {
        self.dtype
    }
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn data(&self) -> std::borrow::Cow<'_, [u8]> {
        (&self.data[..]).into()
    }
    fn data_len(&self) -> usize {
        self.data.len()
    }
}

fn to_bytes(t: &Tensor) -> Result<Bytes> {
    let t = t.to(Device::Cpu).contiguous();
    let shape = t.size().iter().map(|&d| d as usize).collect();
    let (dtype, data) = match t.kind() {
        Kind::Int64 => (safetensors::Dtype::I64, Vec::<i64>::try_from(t.flatten(0, -1))?.iter().flat_map(|v| v.to_le_bytes()).collect()),
        _ => (safetensors::Dtype::F32, Vec::<f32>::try_from(t.to_kind(Kind::Float).flatten(0, -1))?.iter().flat_map(|v| v.to_le_bytes()).collect()),
    };
    Ok(Bytes { dtype, shape, data })
}

/// Writes tensors (f32, or i64 for integer buffers) with string metadata, atomically.
pub fn write_safetensors(path: &Path, tensors: &[(String, Tensor)], metadata: HashMap<String, String>) -> Result<()> {
    let bytes: Vec<(String, Bytes)> = tensors.iter().map(|(k, t)| Ok((k.clone(), to_bytes(t)?))).collect::<Result<_>>()?;
    let data = safetensors::serialize(bytes.iter().map(|(k, b)| (k.as_str(), b)), &Some(metadata))?;
    crate::util::write_atomic(path, &data)
}

/// Reads the metadata of a safetensors file.
pub fn read_safetensors_metadata(path: &Path) -> Result<HashMap<String, String>> {
    let buffer = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&buffer)?;
    Ok(meta.metadata().clone().unwrap_or_default())
}
