//! Vertex positions (and other scalar vertex properties, e.g. ScanNet's `label`) from PLY
//! files (ascii, binary little- and big-endian).
//!
//! Written here because the PLY crates on crates.io are unmaintained and heavier than
//! this: we need only a few scalar properties of the `vertex` element, skipping every
//! other property and any elements before it. Also writes point clouds and meshes with
//! per-vertex properties (binary little-endian).

use std::io::{BufRead, BufReader, Read, Write};
use std::path::Path;

use super::SceneError;

#[derive(Clone, Copy, PartialEq)]
enum Encoding {
    Ascii,
    BinaryLe,
    BinaryBe,
}

struct Element {
    name: String,
    count: usize,
    /// (name, size in bytes, type name); list properties are `(name, 0, "list:<count type>:<item type>")`.
    properties: Vec<(String, usize, String)>,
}

fn type_size(t: &str) -> Option<usize> {
    Some(match t {
        "char" | "uchar" | "int8" | "uint8" => 1,
        "short" | "ushort" | "int16" | "uint16" => 2,
        "int" | "uint" | "float" | "int32" | "uint32" | "float32" => 4,
        "double" | "float64" => 8,
        _ => return None,
    })
}

fn read_scalar(bytes: &[u8], t: &str, enc: Encoding) -> f64 {
    macro_rules! num {
        ($ty:ty) => {{
            let arr: [u8; std::mem::size_of::<$ty>()] = bytes.try_into().unwrap();
            if enc == Encoding::BinaryLe {
                <$ty>::from_le_bytes(arr) as f64
            } else {
                <$ty>::from_be_bytes(arr) as f64
            }
        }};
    }
    match t {
        "char" | "int8" => bytes[0] as i8 as f64,
        "uchar" | "uint8" => bytes[0] as f64,
        "short" | "int16" => num!(i16),
        "ushort" | "uint16" => num!(u16),
        "int" | "int32" => num!(i32),
        "uint" | "uint32" => num!(u32),
        "float" | "float32" => num!(f32),
        _ => num!(f64),
    }
}

/// Reads the `x y z` of every vertex, as f32 triples.
pub fn read_points(path: &Path) -> Result<Vec<[f32; 3]>, SceneError> {
    let rows = read_vertex_properties(path, &["x", "y", "z"])?;
    Ok(rows
        .chunks_exact(3)
        .map(|r| [r[0] as f32, r[1] as f32, r[2] as f32])
        .collect())
}

/// Each vertex's position and its integer property `label` (e.g. ScanNet's
/// `*_vh_clean_2.labels.ply`, whose `label` is the NYU40 class id).
pub fn read_labelled_points(
    path: &Path,
    label: &str,
) -> Result<(Vec<[f32; 3]>, Vec<i64>), SceneError> {
    let rows = read_vertex_properties(path, &["x", "y", "z", label])?;
    let points = rows
        .chunks_exact(4)
        .map(|r| [r[0] as f32, r[1] as f32, r[2] as f32])
        .collect();
    Ok((points, rows.chunks_exact(4).map(|r| r[3] as i64).collect()))
}

/// The named scalar properties of every vertex, vertex-major (`names.len()` values each).
pub fn read_vertex_properties(path: &Path, names: &[&str]) -> Result<Vec<f64>, SceneError> {
    let bad = |reason: String| SceneError::BadFile {
        path: path.into(),
        reason,
    };
    let file = std::fs::File::open(path).map_err(|e| SceneError::io(path, e))?;
    let mut reader = BufReader::new(file);
    let mut line = String::new();
    let next_line =
        |reader: &mut BufReader<std::fs::File>, line: &mut String| -> Result<(), SceneError> {
            line.clear();
            if reader
                .read_line(line)
                .map_err(|e| SceneError::io(path, e))?
                == 0
            {
                return Err(bad("header ends before end_header".into()));
            }
            Ok(())
        };
    next_line(&mut reader, &mut line)?;
    if line.trim_end() != "ply" {
        return Err(bad("not a PLY file (first line is not `ply`)".into()));
    }
    let mut encoding = None;
    let mut elements: Vec<Element> = Vec::new();
    loop {
        next_line(&mut reader, &mut line)?;
        let words: Vec<&str> = line.split_whitespace().collect();
        match words.as_slice() {
            ["format", "ascii", _] => encoding = Some(Encoding::Ascii),
            ["format", "binary_little_endian", _] => encoding = Some(Encoding::BinaryLe),
            ["format", "binary_big_endian", _] => encoding = Some(Encoding::BinaryBe),
            ["element", name, count] => elements.push(Element {
                name: name.to_string(),
                count: count
                    .parse()
                    .map_err(|_| bad(format!("bad element count {count:?}")))?,
                properties: vec![],
            }),
            ["property", "list", count_t, item_t, name] => {
                let el = elements
                    .last_mut()
                    .ok_or_else(|| bad("property before any element".into()))?;
                el.properties
                    .push((name.to_string(), 0, format!("list:{count_t}:{item_t}")));
            }
            ["property", t, name] => {
                let size =
                    type_size(t).ok_or_else(|| bad(format!("unknown property type {t:?}")))?;
                let el = elements
                    .last_mut()
                    .ok_or_else(|| bad("property before any element".into()))?;
                el.properties.push((name.to_string(), size, t.to_string()));
            }
            ["end_header"] => break,
            _ => {} // comment, obj_info, blank
        }
    }
    let encoding = encoding.ok_or_else(|| bad("header has no format line".into()))?;
    let mut points: Vec<f64> = Vec::new();
    for element in &elements {
        let is_vertex = element.name == "vertex";
        let index_of = |n: &str| element.properties.iter().position(|p| p.0 == n);
        let xyz: Option<Vec<usize>> = if is_vertex {
            let found: Option<Vec<usize>> = names.iter().map(|n| index_of(n)).collect();
            match found {
                Some(found) => Some(found),
                None => {
                    return Err(bad(format!(
                        "vertex element lacks one of the properties {}",
                        names.join(", ")
                    )));
                }
            }
        } else {
            None
        };
        if let Some(xyz) = &xyz
            && let Some(&list) = xyz
                .iter()
                .find(|&&i| element.properties[i].2.starts_with("list:"))
        {
            return Err(bad(format!(
                "vertex property {} is a list, not a number",
                element.properties[list].0
            )));
        }
        if encoding == Encoding::Ascii {
            for row in 0..element.count {
                next_line(&mut reader, &mut line).map_err(|_| {
                    bad(format!(
                        "ends at {} row {row} of {}",
                        element.name, element.count
                    ))
                })?;
                if let Some(xyz) = &xyz {
                    let words: Vec<&str> = line.split_whitespace().collect();
                    for (slot, &idx) in xyz.iter().enumerate() {
                        points.push(words.get(idx).and_then(|w| w.parse().ok()).ok_or_else(
                            || bad(format!("vertex {row}: unreadable {}", names[slot])),
                        )?);
                    }
                }
            }
        } else {
            for row in 0..element.count {
                let mut p = vec![0f64; names.len()];
                for (idx, (_, size, t)) in element.properties.iter().enumerate() {
                    let mut buf = [0u8; 8];
                    let short = |_| {
                        bad(format!(
                            "file ends inside {} {row} of {}",
                            element.name, element.count
                        ))
                    };
                    if let Some(rest) = t.strip_prefix("list:") {
                        let (count_t, item_t) = rest.split_once(':').unwrap();
                        let (cs, is) = (
                            type_size(count_t).ok_or_else(|| bad("bad list type".into()))?,
                            type_size(item_t).ok_or_else(|| bad("bad list type".into()))?,
                        );
                        reader.read_exact(&mut buf[..cs]).map_err(short)?;
                        let count = read_scalar(&buf[..cs], count_t, encoding) as usize;
                        std::io::copy(
                            &mut (&mut reader).take((count * is) as u64),
                            &mut std::io::sink(),
                        )
                        .map_err(|e| SceneError::io(path, e))?;
                        continue;
                    }
                    reader.read_exact(&mut buf[..*size]).map_err(short)?;
                    if let Some(xyz) = &xyz {
                        for (slot, _) in xyz.iter().enumerate().filter(|(_, i)| **i == idx) {
                            p[slot] = read_scalar(&buf[..*size], t, encoding);
                        }
                    }
                }
                if xyz.is_some() {
                    points.extend_from_slice(&p);
                }
            }
        }
        if is_vertex {
            return Ok(points);
        }
    }
    Err(bad("no vertex element".into()))
}

/// One per-vertex property column of a PLY being written.
#[derive(Clone, Copy, Debug)]
pub enum PlyColumn<'a> {
    /// `uchar red`, `uchar green`, `uchar blue`, as MeshLab, CloudCompare and Open3D read
    /// vertex colours.
    Rgb(&'a [[u8; 3]]),
    F32(&'a str, &'a [f32]),
    I32(&'a str, &'a [i32]),
}

impl PlyColumn<'_> {
    fn len(&self) -> usize {
        match self {
            PlyColumn::Rgb(v) => v.len(),
            PlyColumn::F32(_, v) => v.len(),
            PlyColumn::I32(_, v) => v.len(),
        }
    }
}

/// Writes vertices with extra scalar properties (and, when `triangles` is not empty,
/// faces as `uchar`-counted `uint` index lists) as a binary little-endian PLY, readable by
/// MeshLab, CloudCompare, Open3D and Blender. Every column must have one value per vertex.
pub fn write_ply(
    path: &Path,
    vertices: &[[f32; 3]],
    columns: &[PlyColumn<'_>],
    triangles: &[[u32; 3]],
) -> Result<(), SceneError> {
    if let Some(column) = columns.iter().find(|c| c.len() != vertices.len()) {
        return Err(SceneError::BadFile {
            path: path.into(),
            reason: format!(
                "a PLY column has {} values for {} vertices ({column:?})",
                column.len(),
                vertices.len()
            ),
        });
    }
    let io = |e| SceneError::io(path, e);
    let mut header = format!(
        "ply\nformat binary_little_endian 1.0\ncomment written by lesv\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\n",
        vertices.len()
    );
    for column in columns {
        match column {
            PlyColumn::Rgb(_) => {
                header.push_str("property uchar red\nproperty uchar green\nproperty uchar blue\n")
            }
            PlyColumn::F32(name, _) => header.push_str(&format!("property float {name}\n")),
            PlyColumn::I32(name, _) => header.push_str(&format!("property int {name}\n")),
        }
    }
    if !triangles.is_empty() {
        header.push_str(&format!(
            "element face {}\nproperty list uchar uint vertex_indices\n",
            triangles.len()
        ));
    }
    header.push_str("end_header\n");
    let mut out = std::io::BufWriter::new(std::fs::File::create(path).map_err(io)?);
    out.write_all(header.as_bytes()).map_err(io)?;
    for (i, p) in vertices.iter().enumerate() {
        for v in p {
            out.write_all(&v.to_le_bytes()).map_err(io)?;
        }
        for column in columns {
            match column {
                PlyColumn::Rgb(v) => out.write_all(&v[i]),
                PlyColumn::F32(_, v) => out.write_all(&v[i].to_le_bytes()),
                PlyColumn::I32(_, v) => out.write_all(&v[i].to_le_bytes()),
            }
            .map_err(io)?;
        }
    }
    for t in triangles {
        out.write_all(&[3]).map_err(io)?;
        for i in t {
            out.write_all(&i.to_le_bytes()).map_err(io)?;
        }
    }
    out.flush().map_err(io)
}

/// Writes points with RGB colours as a binary little-endian PLY.
pub fn write_coloured_points(
    path: &Path,
    points: &[[f32; 3]],
    colours: &[[u8; 3]],
) -> Result<(), SceneError> {
    write_ply(path, points, &[PlyColumn::Rgb(colours)], &[])
}

/// Writes a triangle mesh as a binary little-endian PLY (vertices, then faces).
pub fn write_mesh(
    path: &Path,
    vertices: &[[f32; 3]],
    triangles: &[[u32; 3]],
) -> Result<(), SceneError> {
    write_ply(path, vertices, &[], triangles)
}
