//! NumPy `.npy` arrays (format versions 1-3): little-endian `f4`/`f8`/`i4`/`i8` in C order, read
//! into f64; written as `<f8`. The format is a fixed magic string, a Python-literal header
//! (`descr`, `fortran_order`, `shape`) and the raw values.
use std::io::Write;

/// An array read from a `.npy` file: values in C order and the shape.
#[derive(Clone, Debug, PartialEq)]
pub struct NpyArray {
    pub shape: Vec<usize>,
    pub data: Vec<f64>,
}

const MAGIC: &[u8] = b"\x93NUMPY";

/// Parse `.npy` bytes; errors say what is wrong (the caller names the file and field).
pub fn parse(bytes: &[u8]) -> Result<NpyArray, String> {
    if bytes.len() < 10 || &bytes[..6] != MAGIC {
        return Err("not a NumPy .npy array (no \\x93NUMPY magic)".into());
    }
    let major = bytes[6];
    let (hlen, start) = match major {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 if bytes.len() >= 12 => (
            u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
            12,
        ),
        _ => {
            return Err(format!(
                ".npy format version {major} is not supported (1 to 3 are)"
            ))
        }
    };
    let header = bytes
        .get(start..start + hlen)
        .ok_or("the .npy header is cut short")?;
    let header = std::str::from_utf8(header).map_err(|_| "the .npy header is not text")?;
    let descr = dict_value(header, "descr")?;
    let descr = descr.trim_matches(|c| c == '\'' || c == '"');
    let fortran = dict_value(header, "fortran_order")?;
    if fortran.trim() != "False" {
        return Err(
            "the array is in Fortran order; save it in C order (numpy.ascontiguousarray)".into(),
        );
    }
    let shape_text = dict_value(header, "shape")?;
    let shape: Vec<usize> = shape_text
        .trim()
        .trim_start_matches('(')
        .trim_end_matches(')')
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.parse::<usize>()
                .map_err(|_| format!("bad .npy shape {shape_text}"))
        })
        .collect::<Result<_, _>>()?;
    let count: usize = shape.iter().product();
    let raw = &bytes[start + hlen..];
    let (width, read): (usize, fn(&[u8]) -> f64) = match descr {
        "<f8" => (8, |b| f64::from_le_bytes(b.try_into().unwrap())),
        "<f4" => (4, |b| f32::from_le_bytes(b.try_into().unwrap()) as f64),
        "<i8" => (8, |b| i64::from_le_bytes(b.try_into().unwrap()) as f64),
        "<i4" => (4, |b| i32::from_le_bytes(b.try_into().unwrap()) as f64),
        other => {
            return Err(format!(
            "dtype {other} is not supported (little-endian float32, float64, int32 or int64 are)"
        ))
        }
    };
    if raw.len() != count * width {
        return Err(format!(
            "shape {shape:?} of {descr} needs {} bytes of data, the file holds {}",
            count * width,
            raw.len()
        ));
    }
    Ok(NpyArray {
        shape,
        data: raw.chunks_exact(width).map(read).collect(),
    })
}

/// The text of `key`'s value in the header's Python dict literal.
fn dict_value<'a>(header: &'a str, key: &str) -> Result<&'a str, String> {
    let pats = [format!("'{key}'"), format!("\"{key}\"")];
    let at = pats
        .iter()
        .find_map(|p| header.find(p.as_str()).map(|i| i + p.len()))
        .ok_or_else(|| format!("the .npy header has no `{key}`"))?;
    let rest = header[at..]
        .trim_start()
        .strip_prefix(':')
        .ok_or_else(|| format!("the .npy header's `{key}` has no value"))?;
    let rest = rest.trim_start();
    let end = if rest.starts_with('(') {
        rest.find(')').map(|i| i + 1)
    } else {
        rest.find([',', '}'])
    }
    .ok_or_else(|| format!("the .npy header's `{key}` is not terminated"))?;
    Ok(&rest[..end])
}

/// `.npy` bytes (version 1.0, `<f8`, C order) of `data` with `shape`.
pub fn to_bytes(shape: &[usize], data: &[f64]) -> Vec<u8> {
    assert_eq!(shape.iter().product::<usize>(), data.len());
    let dims: Vec<String> = shape.iter().map(|s| s.to_string()).collect();
    let shape_text = if dims.len() == 1 {
        format!("({},)", dims[0])
    } else {
        format!("({})", dims.join(", "))
    };
    let mut header = format!("{{'descr': '<f8', 'fortran_order': False, 'shape': {shape_text}, }}");
    // pad so that the data starts on a 64-byte boundary; the header ends in a newline
    let total = 10 + header.len() + 1;
    header.push_str(&" ".repeat((64 - total % 64) % 64));
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + data.len() * 8);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&[1, 0]);
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for v in data {
        out.write_all(&v.to_le_bytes()).unwrap();
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn npy_round_trips_and_aligns() {
        let data: Vec<f64> = (0..24).map(|i| i as f64 * 0.5 - 3.0).collect();
        let b = to_bytes(&[2, 3, 4], &data);
        let hlen = u16::from_le_bytes([b[8], b[9]]) as usize;
        assert_eq!((10 + hlen) % 64, 0);
        let a = parse(&b).unwrap();
        assert_eq!(a.shape, vec![2, 3, 4]);
        assert_eq!(a.data, data);
        assert_eq!(
            parse(&to_bytes(&[3], &[1.0, 2.0, 3.0])).unwrap().shape,
            vec![3]
        );
    }

    /// Bytes as numpy writes them: `np.save(f, np.array([[1.5, -2], [3, 4]], dtype=np.float32))`.
    #[test]
    fn reads_float32_as_numpy_writes_it() {
        let mut b = b"\x93NUMPY\x01\x00".to_vec();
        let mut h = "{'descr': '<f4', 'fortran_order': False, 'shape': (2, 2), }".to_string();
        h.push_str(&" ".repeat((64 - (10 + h.len() + 1) % 64) % 64));
        h.push('\n');
        b.extend_from_slice(&(h.len() as u16).to_le_bytes());
        b.extend_from_slice(h.as_bytes());
        for v in [1.5f32, -2.0, 3.0, 4.0] {
            b.extend_from_slice(&v.to_le_bytes());
        }
        let a = parse(&b).unwrap();
        assert_eq!((a.shape, a.data), (vec![2, 2], vec![1.5, -2.0, 3.0, 4.0]));
        // cut short, Fortran order and unsupported dtypes are named
        assert!(parse(&b[..b.len() - 1])
            .unwrap_err()
            .contains("needs 16 bytes"));
        let mut fo = b.clone();
        let i = fo.windows(5).position(|w| w == b"False").unwrap();
        fo[i..i + 5].copy_from_slice(b"True ");
        assert!(parse(&fo).unwrap_err().contains("Fortran order"));
        let mut u8d = b.clone();
        let i = u8d.windows(3).position(|w| w == b"<f4").unwrap();
        u8d[i..i + 3].copy_from_slice(b"|u1");
        assert!(parse(&u8d).unwrap_err().contains("dtype |u1"));
        assert!(parse(b"PK\x03\x04 not npy").unwrap_err().contains("magic"));
    }
}
