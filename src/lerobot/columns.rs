//! Arrow columns as LeRobot writes them, turned into plain values: numeric features (fixed-size
//! lists, lists or scalars of f32/f64; flags as 0 and 1), integer bookkeeping columns, string lists (an episode's
//! tasks) and image structs (`{bytes, path}`).

use std::path::Path;

use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, Int32Type, Int64Type};
use arrow_array::{Array, GenericListArray, OffsetSizeTrait};
use arrow_schema::DataType;

/// `dim` f32 values per row, row after row.
pub fn f32_rows(array: &dyn Array, dim: usize) -> Result<Vec<f32>, String> {
    if array.null_count() > 0 {
        return Err(format!("{} empty (null) rows", array.null_count()));
    }
    let scalars = |a: &dyn Array| -> Result<Vec<f32>, String> {
        match a.data_type() {
            DataType::Float32 => Ok(a.as_primitive::<Float32Type>().values().to_vec()),
            DataType::Float64 => {
                Ok(a.as_primitive::<Float64Type>().values().iter().map(|&v| v as f32).collect())
            }
            t => Err(format!("values of type {t}, not float32 or float64")),
        }
    };
    let values = match array.data_type() {
        DataType::Float32 | DataType::Float64 => scalars(array)?,
        // Flags (`next.done`, `next.success`) as 0 and 1.
        DataType::Boolean => {
            array.as_boolean().iter().map(|b| if b == Some(true) { 1.0 } else { 0.0 }).collect()
        }
        DataType::FixedSizeList(_, n) => {
            let list = array.as_fixed_size_list();
            let v = scalars(list.values().as_ref())?;
            // A sliced list array starts part-way into its values.
            let start = list.offset() * *n as usize;
            v[start..start + list.len() * *n as usize].to_vec()
        }
        DataType::List(_) => list_values(array.as_list::<i32>(), dim, scalars)?,
        DataType::LargeList(_) => list_values(array.as_list::<i64>(), dim, scalars)?,
        t => return Err(format!("a column of type {t}; expected float32 values or lists of them")),
    };
    if values.len() != array.len() * dim {
        return Err(format!("{} values for {} rows of {dim}", values.len(), array.len()));
    }
    Ok(values)
}

pub fn i64_values(array: &dyn Array) -> Result<Vec<i64>, String> {
    if array.null_count() > 0 {
        return Err("empty (null) rows in an index column".into());
    }
    match array.data_type() {
        DataType::Int64 => Ok(array.as_primitive::<Int64Type>().values().to_vec()),
        DataType::Int32 => {
            Ok(array.as_primitive::<Int32Type>().values().iter().map(|&v| i64::from(v)).collect())
        }
        t => Err(format!("an index column of type {t}, not int64")),
    }
}

/// Each row's list of strings (an episode's tasks); an empty list for a null row.
pub fn string_lists(array: &dyn Array) -> Result<Vec<Vec<String>>, String> {
    let strings = |a: &dyn Array| -> Result<Vec<String>, String> {
        match a.data_type() {
            DataType::Utf8 => {
                Ok(a.as_string::<i32>().iter().map(|s| s.unwrap_or_default().to_owned()).collect())
            }
            DataType::LargeUtf8 => {
                Ok(a.as_string::<i64>().iter().map(|s| s.unwrap_or_default().to_owned()).collect())
            }
            t => Err(format!("tasks of type {t}, not strings")),
        }
    };
    match array.data_type() {
        DataType::List(_) => each_row(array.as_list::<i32>(), strings),
        DataType::LargeList(_) => each_row(array.as_list::<i64>(), strings),
        _ => Ok(strings(array)?.into_iter().map(|s| vec![s]).collect()),
    }
}

/// A list column's values, `dim` a row (any other row length is refused).
fn list_values<O: OffsetSizeTrait>(
    list: &GenericListArray<O>,
    dim: usize,
    scalars: impl Fn(&dyn Array) -> Result<Vec<f32>, String>,
) -> Result<Vec<f32>, String> {
    let v = scalars(list.values().as_ref())?;
    let offsets: Vec<usize> = list.value_offsets().iter().map(|o| o.as_usize()).collect();
    if offsets.windows(2).any(|w| w[1] - w[0] != dim) {
        return Err(format!("rows of other lengths than {dim}"));
    }
    Ok(v[offsets[0]..offsets[list.len()]].to_vec())
}

/// `read` of each row's list; an empty result for a null row.
fn each_row<O: OffsetSizeTrait, T>(
    list: &GenericListArray<O>,
    read: impl Fn(&dyn Array) -> Result<Vec<T>, String>,
) -> Result<Vec<Vec<T>>, String> {
    (0..list.len())
        .map(|i| if list.is_null(i) { Ok(Vec::new()) } else { read(list.value(i).as_ref()) })
        .collect()
}

/// Each row's encoded image: the struct's `bytes`, or the file its `path` names (relative to the
/// dataset's root) where the bytes are absent.
pub fn image_bytes(array: &dyn Array, root: &Path) -> Result<Vec<Vec<u8>>, String> {
    let DataType::Struct(_) = array.data_type() else {
        return Err(format!("an image column of type {}, not {{bytes, path}}", array.data_type()));
    };
    let s = array.as_struct();
    let bytes = s.column_by_name("bytes");
    let paths = s.column_by_name("path");
    (0..s.len())
        .map(|i| {
            if let Some(b) = bytes.filter(|b| !b.is_null(i)) {
                return match b.data_type() {
                    DataType::Binary => Ok(b.as_binary::<i32>().value(i).to_vec()),
                    DataType::LargeBinary => Ok(b.as_binary::<i64>().value(i).to_vec()),
                    t => Err(format!("image bytes of type {t}")),
                };
            }
            let p = paths
                .filter(|p| !p.is_null(i))
                .ok_or("an image row with neither bytes nor a path")?;
            let rel = match p.data_type() {
                DataType::Utf8 => p.as_string::<i32>().value(i).to_owned(),
                DataType::LargeUtf8 => p.as_string::<i64>().value(i).to_owned(),
                t => return Err(format!("an image path of type {t}")),
            };
            std::fs::read(root.join(&rel)).map_err(|e| format!("{rel}: {e}"))
        })
        .collect()
}
