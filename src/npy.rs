//! Writes NumPy `.npy` files (format 1.0, little-endian f32, C order), so features can be
//! compared against PyTorch with nothing but `numpy.load`.

use std::io::Write;
use std::path::Path;

/// Write `data` (row-major, `shape`) as an f32 `.npy` file.
pub fn write_f32(path: &Path, shape: &[usize], data: &[f32]) -> std::io::Result<()> {
    if shape.iter().product::<usize>() != data.len() {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            format!("npy shape {shape:?} does not match {} values", data.len()),
        ));
    }
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let shape_text =
        if dims.len() == 1 { format!("({},)", dims[0]) } else { format!("({})", dims.join(", ")) };
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {shape_text}, }}");
    // The magic, version and length take 10 bytes; the header ends in '\n' and pads to 64.
    let pad = 64 - (10 + header.len() + 1) % 64;
    header.push_str(&" ".repeat(pad % 64));
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + data.len() * 4);
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for x in data {
        out.extend_from_slice(&x.to_le_bytes());
    }
    std::fs::File::create(path)?.write_all(&out)
}

#[cfg(test)]
mod tests {
    #[test]
    fn header_is_aligned() {
        let dir = std::env::temp_dir().join(format!("mcr-npy-{}", std::process::id()));
        super::write_f32(&dir, &[2, 3], &[1.0; 6]).expect("writable temp dir");
        let bytes = std::fs::read(&dir).expect("just written");
        let header_len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
        assert_eq!((10 + header_len) % 64, 0);
        assert_eq!(bytes.len(), 10 + header_len + 24);
        assert!(std::str::from_utf8(&bytes[10..10 + header_len])
            .expect("ascii")
            .contains("'shape': (2, 3)"));
        std::fs::remove_file(dir).ok();
    }
}
