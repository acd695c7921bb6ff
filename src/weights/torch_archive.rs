//! Reads the zip archives `torch.save` writes (PyTorch ≥ 1.6): `<name>/data.pkl` plus one raw
//! storage record per tensor under `<name>/data/`.
//!
//! The pickle goes through [`super::pickle`], which never calls anything; this file only fetches
//! storage bytes and copies strided views out of them.

use std::collections::HashMap;
use std::io::{Cursor, Read};
use std::path::Path;

use super::pickle::{self, StorageDtype, TensorRef, Value};
use super::WeightsError;

/// A tensor as stored: its dtype, shape, and contiguous little-endian bytes.
#[derive(Debug, Clone)]
pub struct RawTensor {
    pub dtype: StorageDtype,
    pub shape: Vec<usize>,
    pub bytes: Vec<u8>,
}

impl RawTensor {
    /// The values as f32, for the float dtypes; `None` for integer and bool tensors.
    pub fn to_f32(&self) -> Option<Vec<f32>> {
        let b = &self.bytes;
        Some(match self.dtype {
            StorageDtype::F32 => {
                b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
            }
            StorageDtype::F64 => b
                .chunks_exact(8)
                .map(|c| {
                    f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]) as f32
                })
                .collect(),
            StorageDtype::BF16 => b
                .chunks_exact(2)
                .map(|c| f32::from_bits(u32::from(u16::from_le_bytes([c[0], c[1]])) << 16))
                .collect(),
            StorageDtype::F16 => {
                b.chunks_exact(2).map(|c| f16_to_f32(u16::from_le_bytes([c[0], c[1]]))).collect()
            }
            _ => return None,
        })
    }
}

fn f16_to_f32(h: u16) -> f32 {
    let sign = u32::from(h >> 15) << 31;
    let exp = u32::from((h >> 10) & 0x1f);
    let mant = u32::from(h & 0x3ff);
    let bits = match (exp, mant) {
        (0, 0) => sign,
        (0, m) => {
            // Subnormal: normalise the mantissa.
            let shift = m.leading_zeros() - 21;
            sign | ((113 - shift) << 23) | ((m << (shift + 1)) & 0x3ff) << 13
        }
        (0x1f, m) => sign | 0x7f80_0000 | (m << 13),
        (e, m) => sign | ((e + 112) << 23) | (m << 13),
    };
    f32::from_bits(bits)
}

/// The archive's pickled object, and a way to fetch the tensors it references.
pub struct TorchArchive<'a> {
    path: &'a Path,
    zip: zip::ZipArchive<Cursor<&'a [u8]>>,
    prefix: String,
    storages: HashMap<String, Vec<u8>>,
    /// What the records may still inflate to, in bytes: a zip entry can declare and inflate to
    /// gigabytes from a few kilobytes, so the whole archive is held to a multiple of its size.
    inflate_budget: u64,
    pub root: Value,
}

/// torch.save stores its records uncompressed; a compressed checkpoint inflates a few times at
/// most. Beyond this multiple of the archive's size (or 64 MiB for a small one) it is a zip bomb.
const INFLATE_FACTOR: u64 = 8;
const INFLATE_FLOOR: u64 = 64 << 20;

impl<'a> TorchArchive<'a> {
    pub fn open(path: &'a Path, bytes: &'a [u8]) -> Result<Self, WeightsError> {
        let corrupt = |why: String| WeightsError::Corrupt { path: path.to_owned(), why };
        let zip = zip::ZipArchive::new(Cursor::new(bytes)).map_err(|e| {
            corrupt(format!(
                "not a readable zip archive ({e}); a truncated download looks like this"
            ))
        })?;
        let pkl = zip
            .file_names()
            .filter_map(Result::ok)
            .find(|n| n.ends_with("data.pkl") && n.matches('/').count() <= 1)
            .map(|n| n.into_owned())
            .ok_or_else(|| WeightsError::Unsupported {
                path: path.to_owned(),
                why: "zip archive has no data.pkl, so it was not written by torch.save".into(),
            })?;
        let prefix = pkl.trim_end_matches("data.pkl").to_owned();
        let inflate_budget = (bytes.len() as u64).saturating_mul(INFLATE_FACTOR).max(INFLATE_FLOOR);
        let mut archive = TorchArchive {
            path,
            zip,
            prefix,
            storages: HashMap::new(),
            inflate_budget,
            root: Value::None,
        };
        if let Ok(order) = archive.record("byteorder") {
            if order != b"little" {
                return Err(WeightsError::Unsupported {
                    path: path.to_owned(),
                    why: format!(
                        "storages are {} endian; only little endian is supported",
                        String::from_utf8_lossy(&order)
                    ),
                });
            }
        }
        let data = archive.record("data.pkl")?;
        archive.root = pickle::parse(&data).map_err(|e| corrupt(format!("data.pkl: {e}")))?;
        Ok(archive)
    }

    fn record(&mut self, name: &str) -> Result<Vec<u8>, WeightsError> {
        let full = format!("{}{name}", self.prefix);
        let corrupt = |why: String| WeightsError::Corrupt { path: self.path.to_owned(), why };
        let budget = self.inflate_budget;
        let file = self.zip.by_name(&full).map_err(|e| corrupt(format!("record {full}: {e}")))?;
        let bomb = |size: u64| {
            corrupt(format!("record {full} inflates to {size} bytes or more, beyond {budget} bytes left of {INFLATE_FACTOR}x the archive's size (a zip bomb?)"))
        };
        // Before inflating: what the entry declares. While inflating: what it really gives,
        // since the declared size is the entry's own word.
        if file.size() > budget {
            return Err(bomb(file.size()));
        }
        let mut out = Vec::with_capacity(file.size() as usize);
        let mut limited = file.take(budget + 1);
        // The zip reader checks each record's CRC at its end, which is how flipped bits show up.
        limited.read_to_end(&mut out).map_err(|e| corrupt(format!("record {full}: {e}")))?;
        if out.len() as u64 > budget {
            return Err(bomb(out.len() as u64));
        }
        self.inflate_budget -= out.len() as u64;
        Ok(out)
    }

    /// Copy the tensor a [`TensorRef`] describes out of its storage, as contiguous bytes.
    pub fn tensor(&mut self, name: &str, t: &TensorRef) -> Result<RawTensor, WeightsError> {
        if !self.storages.contains_key(&t.storage_key) {
            let bytes = self.record(&format!("data/{}", t.storage_key))?;
            self.storages.insert(t.storage_key.clone(), bytes);
        }
        let storage = &self.storages[&t.storage_key];
        let esize = t.dtype.size();
        let corrupt = |why: String| WeightsError::Corrupt {
            path: self.path.to_owned(),
            why: format!("tensor {name}: {why}"),
        };
        let numel = t
            .shape
            .iter()
            .try_fold(1usize, |n, &d| n.checked_mul(d))
            .ok_or_else(|| corrupt(format!("its shape {:?} overflows", t.shape)))?;
        // A view may repeat elements (stride 0) but, in a checkpoint, not hold more than its
        // storage: the copy below is then bounded by the file's size.
        if numel.checked_mul(esize).is_none_or(|b| b > storage.len()) {
            return Err(corrupt(format!(
                "its shape {:?} holds more than its storage record data/{} ({} bytes); save the tensor .contiguous()",
                t.shape,
                t.storage_key,
                storage.len()
            )));
        }
        // The furthest element any index can reach must lie inside the storage.
        let last = t.shape.iter().zip(&t.stride).try_fold(t.offset, |at, (&n, &s)| {
            n.saturating_sub(1).checked_mul(s).and_then(|step| at.checked_add(step))
        });
        if numel > 0
            && last
                .and_then(|l| l.checked_add(1))
                .and_then(|l| l.checked_mul(esize))
                .is_none_or(|end| end > storage.len())
        {
            return Err(corrupt(format!(
                "it reaches past the end of its storage record data/{}",
                t.storage_key
            )));
        }
        let contiguous = t
            .shape
            .iter()
            .zip(&t.stride)
            .rev()
            .try_fold(1usize, |expect, (&n, &s)| (n <= 1 || s == expect).then_some(expect * n))
            .is_some();
        if numel == 0 || contiguous {
            let bytes = if numel == 0 {
                Vec::new()
            } else {
                storage[t.offset * esize..(t.offset + numel) * esize].to_vec()
            };
            return Ok(RawTensor { dtype: t.dtype, shape: t.shape.clone(), bytes });
        }
        let mut bytes = Vec::with_capacity(numel * esize);
        let mut index = vec![0usize; t.shape.len()];
        for _ in 0..numel {
            let at = t.offset + index.iter().zip(&t.stride).map(|(i, s)| i * s).sum::<usize>();
            bytes.extend_from_slice(&storage[at * esize..(at + 1) * esize]);
            for d in (0..index.len()).rev() {
                index[d] += 1;
                if index[d] < t.shape[d] {
                    break;
                }
                index[d] = 0;
            }
        }
        Ok(RawTensor { dtype: t.dtype, shape: t.shape.clone(), bytes })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A stored zip holding `archive/data.pkl` = `pkl`, its size in both headers then set to
    /// `declared`.
    fn zip_declaring(pkl: &[u8], declared: u32) -> Vec<u8> {
        use std::io::Write;
        let mut w = zip::ZipWriter::new(Cursor::new(Vec::new()));
        let options = zip::write::SimpleFileOptions::default()
            .compression_method(zip::CompressionMethod::Stored);
        w.start_file("archive/data.pkl", options).expect("entry");
        w.write_all(pkl).expect("write");
        let mut bytes = w.finish().expect("finish").into_inner();
        // The uncompressed size: offset 22 of the local header, 24 of the central one.
        for (signature, offset) in [(b"PK\x03\x04", 22), (b"PK\x01\x02", 24)] {
            let at = bytes.windows(4).position(|w| w == signature).expect("header");
            bytes[at + offset..at + offset + 4].copy_from_slice(&declared.to_le_bytes());
        }
        bytes
    }

    #[test]
    fn a_record_declaring_gigabytes_is_refused_before_anything_is_allocated() {
        let pkl = b"\x80\x02N.";
        let path = Path::new("bomb.pth");
        let honest = zip_declaring(pkl, pkl.len() as u32);
        assert!(
            TorchArchive::open(path, &honest).is_ok(),
            "the honest archive must open, or the bomb proves nothing"
        );
        let bomb = zip_declaring(pkl, 2_000_000_000);
        let started = std::time::Instant::now();
        let e = TorchArchive::open(path, &bomb).err().expect("refused");
        assert!(e.to_string().contains("zip bomb") && e.to_string().contains("data.pkl"), "{e}");
        assert!(started.elapsed() < std::time::Duration::from_secs(1));
    }

    #[test]
    fn half_precision_decodes() {
        let bits = |h| f16_to_f32(h).to_bits();
        assert_eq!(bits(0x3c00), 1.0f32.to_bits());
        assert_eq!(bits(0xc000), (-2.0f32).to_bits());
        assert_eq!(bits(0x3555), 0.333_251_95f32.to_bits());
        assert_eq!(bits(0x0001), 5.960_464_5e-8f32.to_bits()); // smallest subnormal
        assert_eq!(bits(0x0200), 3.051_757_8e-5f32.to_bits()); // a larger subnormal
        assert!(f16_to_f32(0x7e00).is_nan());
        assert_eq!(bits(0x7c00), f32::INFINITY.to_bits());
    }
}
