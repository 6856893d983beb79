//! `.npy` arrays in and out, through `npyz`: float arrays of any of f16/f32/f64 read as
//! f32 (features, depth, points, embeddings), and f32/i32 arrays written.

use std::fs::File;
use std::io::{BufReader, BufWriter};
use std::path::Path;

use half::f16;
use npyz::WriterBuilder;

use super::SceneError;

/// A float array read from `.npy`, converted to `T` (f32 unless asked), in C
/// (row-major) order.
#[derive(Clone, Debug)]
pub struct NpyArray<T = f32> {
    pub shape: Vec<usize>,
    pub data: Vec<T>,
    /// The file's element type without its byte-order mark (`f2`, `f4`, `f8`).
    pub dtype: String,
}

type NpyReader = npyz::NpyFile<BufReader<File>>;

/// Opens an `.npy` file and reads its header: the reader, the shape, and the dtype as
/// numpy writes it without the byte-order mark (`f4`, `i8`, ...).
fn open(path: &Path) -> Result<(NpyReader, Vec<usize>, String), SceneError> {
    let file = File::open(path).map_err(|e| SceneError::io(path, e))?;
    open_file(file, path)
}

/// [`open`] on a file already opened (e.g. through a job's access rules). Refuses a
/// header whose shape needs more bytes than the file holds, so a crafted header cannot
/// make the reader allocate what is not there.
fn open_file(file: File, path: &Path) -> Result<(NpyReader, Vec<usize>, String), SceneError> {
    let file_len = file.metadata().map_err(|e| SceneError::io(path, e))?.len();
    let npy = npyz::NpyFile::new(BufReader::new(file))
        .map_err(|e| bad(path, format!("not a readable .npy file: {e}")))?;
    if npy.order() == npyz::Order::Fortran {
        return Err(bad(
            path,
            "Fortran-ordered arrays are not supported; save with np.ascontiguousarray".into(),
        ));
    }
    let shape: Vec<usize> = npy.shape().iter().map(|&d| d as usize).collect();
    let dtype = match npy.dtype() {
        npyz::DType::Plain(ts) => ts
            .to_string()
            .trim_start_matches(['<', '>', '|', '='])
            .to_string(),
        other => {
            return Err(bad(
                path,
                format!("expected a plain numeric array, found dtype {other:?}"),
            ));
        }
    };
    let item = match dtype.as_bytes().last() {
        Some(d) if d.is_ascii_digit() => (d - b'0') as u64,
        _ => 1,
    };
    let needed = shape
        .iter()
        .try_fold(item, |acc, &d| acc.checked_mul(d as u64));
    if needed.is_none_or(|n| n > file_len) {
        return Err(bad(
            path,
            format!(
                "its header claims shape {shape:?} of {dtype}, more data than the file's {file_len} bytes hold"
            ),
        ));
    }
    Ok((npy, shape, dtype))
}

fn bad(path: &Path, reason: String) -> SceneError {
    SceneError::BadFile {
        path: path.into(),
        reason,
    }
}

/// The shape and dtype (`f2`, `f4`, ...) of an `.npy` file, from its header alone.
pub fn header(path: &Path) -> Result<(Vec<usize>, String), SceneError> {
    let (_, shape, dtype) = open(path)?;
    Ok((shape, dtype))
}

pub fn read_f32(path: &Path) -> Result<NpyArray, SceneError> {
    let file = File::open(path).map_err(|e| SceneError::io(path, e))?;
    read_float_file(file, path, |_| Ok(()))
}

/// The element types an `.npy` float array may be read as: f32, or f16 (feature maps,
/// which are f16 on disk and stay so in memory, without a widened copy).
pub trait NpyFloat: Copy + npyz::Deserialize + 'static {
    fn from_f16(v: f16) -> Self;
    fn from_f32(v: f32) -> Self;
    fn from_f64(v: f64) -> Self;
    fn is_finite(self) -> bool;
}

impl NpyFloat for f32 {
    fn from_f16(v: f16) -> f32 {
        v.to_f32()
    }
    fn from_f32(v: f32) -> f32 {
        v
    }
    fn from_f64(v: f64) -> f32 {
        v as f32
    }
    fn is_finite(self) -> bool {
        f32::is_finite(self)
    }
}

impl NpyFloat for f16 {
    fn from_f16(v: f16) -> f16 {
        v
    }
    fn from_f32(v: f32) -> f16 {
        f16::from_f32(v)
    }
    fn from_f64(v: f64) -> f16 {
        f16::from_f64(v)
    }
    fn is_finite(self) -> bool {
        f16::is_finite(self)
    }
}

/// A float array from an opened `file` (`path` names it in errors), converted to `T`
/// (a file of `T` is read without conversion); `check_shape` may refuse the header's
/// shape before any data is read.
pub fn read_float_file<T: NpyFloat>(
    file: File,
    path: &Path,
    check_shape: impl FnOnce(&[usize]) -> Result<(), String>,
) -> Result<NpyArray<T>, SceneError> {
    let (npy, shape, dtype) = open_file(file, path)?;
    check_shape(&shape).map_err(|reason| bad(path, reason))?;
    let read_err = |e: std::io::Error| bad(path, format!("array data unreadable ({dtype}): {e}"));
    // `map` into the same type reuses the vector in place.
    let data: Vec<T> = match dtype.as_str() {
        "f2" => npy
            .into_vec::<f16>()
            .map_err(read_err)?
            .into_iter()
            .map(T::from_f16)
            .collect(),
        "f4" => npy
            .into_vec::<f32>()
            .map_err(read_err)?
            .into_iter()
            .map(T::from_f32)
            .collect(),
        "f8" => npy
            .into_vec::<f64>()
            .map_err(read_err)?
            .into_iter()
            .map(T::from_f64)
            .collect(),
        _ => {
            return Err(bad(
                path,
                format!("dtype {dtype} is not a float type (float16, float32 or float64 expected)"),
            ));
        }
    };
    let expected: usize = shape.iter().product();
    if data.len() != expected {
        return Err(bad(
            path,
            format!(
                "holds {} values, its shape {shape:?} needs {expected}",
                data.len()
            ),
        ));
    }
    Ok(NpyArray { shape, data, dtype })
}

fn write<T: npyz::Serialize + npyz::AutoSerialize + Copy>(
    path: &Path,
    shape: &[usize],
    data: &[T],
) -> Result<(), SceneError> {
    let io = |e: std::io::Error| SceneError::io(path, e);
    let file = File::create(path).map_err(io)?;
    let shape: Vec<u64> = shape.iter().map(|&d| d as u64).collect();
    let mut writer = npyz::WriteOptions::new()
        .default_dtype()
        .shape(&shape)
        .writer(BufWriter::new(file))
        .begin_nd()
        .map_err(io)?;
    writer.extend(data.iter().copied()).map_err(io)?;
    writer.finish().map_err(io)
}

pub fn write_f32(path: &Path, shape: &[usize], data: &[f32]) -> Result<(), SceneError> {
    write(path, shape, data)
}

/// Writes f16 in one block: npyz serialises element by element (about 12 ns each), which
/// made writing feature maps most of the extraction time. The header is NPY format 1.0:
/// magic, version, little-endian header length, then the dict padded with spaces so that
/// the data starts on a 64-byte boundary.
pub fn write_f16(path: &Path, shape: &[usize], data: &[f16]) -> Result<(), SceneError> {
    use std::io::Write;
    let io = |e: std::io::Error| SceneError::io(path, e);
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let shape_text = match dims.len() {
        1 => format!("({},)", dims[0]),
        _ => format!("({})", dims.join(", ")),
    };
    let mut header = format!("{{'descr': '<f2', 'fortran_order': False, 'shape': {shape_text}, }}");
    let unpadded = 10 + header.len() + 1;
    header.push_str(&" ".repeat(unpadded.next_multiple_of(64) - unpadded));
    header.push('\n');
    let header_len = u16::try_from(header.len()).map_err(|_| {
        bad(
            path,
            format!("shape {shape:?} makes too long an .npy header"),
        )
    })?;
    let mut file = BufWriter::new(File::create(path).map_err(io)?);
    file.write_all(b"\x93NUMPY\x01\x00").map_err(io)?;
    file.write_all(&header_len.to_le_bytes()).map_err(io)?;
    file.write_all(header.as_bytes()).map_err(io)?;
    let bits: Vec<u16> = data.iter().map(|v| v.to_bits().to_le()).collect();
    file.write_all(bytemuck::cast_slice(&bits)).map_err(io)?;
    file.flush().map_err(io)
}

pub fn write_i32(path: &Path, shape: &[usize], data: &[i32]) -> Result<(), SceneError> {
    write(path, shape, data)
}

/// Reads an integer array (`int32`, or `int64` within range) as i32, in C order.
pub fn read_i32(path: &Path) -> Result<(Vec<usize>, Vec<i32>), SceneError> {
    let (npy, shape, dtype) = open(path)?;
    let read_err = |e: std::io::Error| bad(path, format!("array data unreadable ({dtype}): {e}"));
    let data = match dtype.as_str() {
        "i4" => npy.into_vec::<i32>().map_err(read_err)?,
        "i8" => npy
            .into_vec::<i64>()
            .map_err(read_err)?
            .into_iter()
            .map(|v| {
                i32::try_from(v).map_err(|_| bad(path, format!("value {v} does not fit int32")))
            })
            .collect::<Result<_, _>>()?,
        _ => return Err(bad(path, format!("dtype {dtype} is not int32 or int64"))),
    };
    Ok((shape, data))
}

/// Writes named arrays as an `.npz` archive, as `numpy.savez` does (one stored `.npy` per
/// array), so that `numpy.load(path)["name"]` reads each back.
pub struct NpzWriter {
    path: std::path::PathBuf,
    zip: zip::ZipWriter<BufWriter<File>>,
}

impl NpzWriter {
    pub fn create(path: &Path) -> Result<NpzWriter, SceneError> {
        let file = File::create(path).map_err(|e| SceneError::io(path, e))?;
        Ok(NpzWriter {
            path: path.into(),
            zip: zip::ZipWriter::new(BufWriter::new(file)),
        })
    }

    /// Adds `name` (without `.npy`): `data` in C order with `shape`.
    pub fn add<T: npyz::Serialize + npyz::AutoSerialize + Copy>(
        &mut self,
        name: &str,
        shape: &[usize],
        data: &[T],
    ) -> Result<(), SceneError> {
        let expected: usize = shape.iter().product();
        if data.len() != expected {
            return Err(bad(
                &self.path,
                format!("array {name}: {} values for shape {shape:?}", data.len()),
            ));
        }
        let dims: Vec<u64> = shape.iter().map(|&d| d as u64).collect();
        let mut npy = Vec::with_capacity(128 + std::mem::size_of_val(data));
        let io = |e: std::io::Error| SceneError::io(&self.path, e);
        let mut writer = npyz::WriteOptions::new()
            .default_dtype()
            .shape(&dims)
            .writer(&mut npy)
            .begin_nd()
            .map_err(io)?;
        writer.extend(data.iter().copied()).map_err(io)?;
        writer.finish().map_err(io)?;
        let options = zip::write::SimpleFileOptions::default()
            .compression_method(zip::CompressionMethod::Stored)
            .large_file(npy.len() as u64 >= zip::ZIP64_BYTES_THR);
        let zipped = |e: zip::result::ZipError| bad(&self.path, e.to_string());
        self.zip
            .start_file(format!("{name}.npy"), options)
            .map_err(zipped)?;
        use std::io::Write;
        self.zip.write_all(&npy).map_err(io)
    }

    pub fn finish(self) -> Result<(), SceneError> {
        let path = self.path;
        let mut file = self.zip.finish().map_err(|e| bad(&path, e.to_string()))?;
        use std::io::Write;
        file.flush().map_err(|e| SceneError::io(&path, e))
    }
}
