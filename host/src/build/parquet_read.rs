//! Reading LeRobot parquet files back: whole files as record batches, and single values
//! of a row by column name with the column's type checked (an error names the column and
//! what it is instead of panicking). `host merge` reads shards with it and `host convert`
//! any v3.0 dataset, so integer and float columns of either width are taken.

use std::path::Path;

use anyhow::{bail, Context, Result};
use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, Int32Type, Int64Type};
use arrow_array::{Array, ArrayRef, RecordBatch};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

/// Every record batch of the parquet file at `path`.
pub(super) fn read_parquet(path: &Path) -> Result<Vec<RecordBatch>> {
    let f =
        std::fs::File::open(path).with_context(|| format!("{}: cannot open", path.display()))?;
    let r = ParquetRecordBatchReaderBuilder::try_new(f)
        .with_context(|| format!("{}: not parquet", path.display()))?
        .build()?;
    r.collect::<Result<Vec<_>, _>>()
        .with_context(|| format!("{}: cannot read", path.display()))
}

pub(super) fn col<'a>(b: &'a RecordBatch, name: &str) -> Result<&'a ArrayRef> {
    b.column_by_name(name)
        .with_context(|| format!("no column {name}"))
}

/// Row `r` of an integer column (int64 or int32), which must not be negative.
pub(super) fn int(b: &RecordBatch, name: &str, r: usize) -> Result<usize> {
    let c = col(b, name)?;
    let v = if let Some(c) = c.as_primitive_opt::<Int64Type>() {
        c.value(r)
    } else if let Some(c) = c.as_primitive_opt::<Int32Type>() {
        c.value(r) as i64
    } else {
        bail!("{name} is {}, not an integer", c.data_type());
    };
    if c.is_null(r) {
        bail!("{name} is null in row {r}");
    }
    usize::try_from(v).with_context(|| format!("{name} is {v} in row {r}"))
}

/// Row `r` of a float column (float64 or float32).
pub(super) fn float(b: &RecordBatch, name: &str, r: usize) -> Result<f64> {
    let c = col(b, name)?;
    if c.is_null(r) {
        bail!("{name} is null in row {r}");
    }
    if let Some(c) = c.as_primitive_opt::<Float64Type>() {
        Ok(c.value(r))
    } else if let Some(c) = c.as_primitive_opt::<Float32Type>() {
        Ok(c.value(r) as f64)
    } else {
        bail!("{name} is {}, not a float", c.data_type());
    }
}

/// Row `r` of a string column (`None` when null).
pub(super) fn text(b: &RecordBatch, name: &str, r: usize) -> Result<Option<String>> {
    let c = col(b, name)?
        .as_string_opt::<i32>()
        .with_context(|| format!("{name} is not a string"))?;
    Ok((!c.is_null(r)).then(|| c.value(r).to_string()))
}

/// Every float64 of row `r` of a (nested) list column, in order.
pub(super) fn floats(b: &RecordBatch, name: &str, r: usize) -> Result<Vec<f64>> {
    fn flat(a: &dyn Array, out: &mut Vec<f64>) -> Result<()> {
        if let Some(l) = a.as_list_opt::<i32>() {
            for i in 0..l.len() {
                flat(l.value(i).as_ref(), out)?;
            }
        } else if let Some(f) = a.as_primitive_opt::<Float64Type>() {
            out.extend(f.values().iter());
        } else if let Some(f) = a.as_primitive_opt::<Int64Type>() {
            out.extend(f.values().iter().map(|v| *v as f64));
        } else {
            bail!("not a list of numbers");
        }
        Ok(())
    }
    let c = col(b, name)?
        .as_list_opt::<i32>()
        .with_context(|| format!("{name} is not a list"))?;
    let mut out = Vec::new();
    flat(c.value(r).as_ref(), &mut out).with_context(|| name.to_string())?;
    Ok(out)
}

/// A column of per-row vectors (fixed-size list, list or large list of float32 or
/// float64) as `rows × dim` float32 values, checking that every row has `dim`.
pub(super) fn vectors(b: &RecordBatch, name: &str, dim: usize) -> Result<Vec<f32>> {
    let c = col(b, name)?;
    let rows = c.len();
    let (values, lengths): (&ArrayRef, Vec<usize>) = if let Some(l) = c.as_fixed_size_list_opt() {
        (l.values(), vec![l.value_length() as usize; rows])
    } else if let Some(l) = c.as_list_opt::<i32>() {
        let o = l.value_offsets();
        (
            l.values(),
            o.windows(2).map(|w| (w[1] - w[0]) as usize).collect(),
        )
    } else if let Some(l) = c.as_list_opt::<i64>() {
        let o = l.value_offsets();
        (
            l.values(),
            o.windows(2).map(|w| (w[1] - w[0]) as usize).collect(),
        )
    } else {
        bail!("{name} is {}, not a list of numbers", c.data_type());
    };
    if let Some(bad) = lengths.iter().position(|n| *n != dim) {
        bail!(
            "{name} has {} values in row {bad}, expected {dim}",
            lengths[bad]
        );
    }
    if c.null_count() > 0 {
        bail!("{name} has {} null rows", c.null_count());
    }
    // The values of the rows, in order (a sliced list starts at its first offset).
    let start = if let Some(l) = c.as_list_opt::<i32>() {
        l.value_offsets()[0] as usize
    } else if let Some(l) = c.as_list_opt::<i64>() {
        l.value_offsets()[0] as usize
    } else {
        0
    };
    let n = rows * dim;
    if start + n > values.len() {
        bail!("{name}: {} values for {rows} rows of {dim}", values.len());
    }
    if values.null_count() > 0 {
        bail!("{name} holds null values");
    }
    if let Some(v) = values.as_primitive_opt::<Float32Type>() {
        Ok(v.values()[start..start + n].to_vec())
    } else if let Some(v) = values.as_primitive_opt::<Float64Type>() {
        Ok(v.values()[start..start + n]
            .iter()
            .map(|x| *x as f32)
            .collect())
    } else {
        bail!(
            "{name} holds {}, not float32 or float64",
            values.data_type()
        );
    }
}

/// A column of integers (int64 or int32) as i64.
pub(super) fn ints(b: &RecordBatch, name: &str) -> Result<Vec<i64>> {
    let c = col(b, name)?;
    if c.null_count() > 0 {
        bail!("{name} has {} null rows", c.null_count());
    }
    if let Some(c) = c.as_primitive_opt::<Int64Type>() {
        Ok(c.values().to_vec())
    } else if let Some(c) = c.as_primitive_opt::<Int32Type>() {
        Ok(c.values().iter().map(|v| *v as i64).collect())
    } else {
        bail!("{name} is {}, not an integer", c.data_type());
    }
}

/// A column of floats (float32 or float64) as f64.
pub(super) fn float_column(b: &RecordBatch, name: &str) -> Result<Vec<f64>> {
    let c = col(b, name)?;
    if c.null_count() > 0 {
        bail!("{name} has {} null rows", c.null_count());
    }
    if let Some(c) = c.as_primitive_opt::<Float32Type>() {
        Ok(c.values().iter().map(|v| *v as f64).collect())
    } else if let Some(c) = c.as_primitive_opt::<Float64Type>() {
        Ok(c.values().to_vec())
    } else {
        bail!("{name} is {}, not a float", c.data_type());
    }
}
