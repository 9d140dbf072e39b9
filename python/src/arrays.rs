//! numpy arrays in and out, validated: each error names the field (and frame) at fault.

use numpy::ndarray::{Array2, Array3};
use numpy::{IntoPyArray, PyArray2, PyArray3, PyReadonlyArrayDyn};
use pyo3::prelude::*;

use crate::value_err;

/// Where a value came from, for error messages: `"frame 3: state"` or `"state"`.
pub(crate) fn place(field: &str, frame: Option<usize>) -> String {
    match frame {
        Some(k) => format!("frame {k}: {field}"),
        None => field.to_string(),
    }
}

/// A 1-D float vector of `len` finite values (float32 or float64 numpy array, or a sequence).
pub(crate) fn vector(
    obj: &Bound<'_, PyAny>,
    field: &str,
    frame: Option<usize>,
    len: usize,
) -> PyResult<Vec<f32>> {
    let at = place(field, frame);
    let (shape, values): (Vec<usize>, Vec<f32>) =
        if let Ok(a) = obj.extract::<PyReadonlyArrayDyn<'_, f32>>() {
            (
                a.as_array().shape().to_vec(),
                a.as_array().iter().copied().collect(),
            )
        } else if let Ok(a) = obj.extract::<PyReadonlyArrayDyn<'_, f64>>() {
            (
                a.as_array().shape().to_vec(),
                a.as_array().iter().map(|&x| x as f32).collect(),
            )
        } else if let Ok(v) = obj.extract::<Vec<f64>>() {
            (vec![v.len()], v.into_iter().map(|x| x as f32).collect())
        } else {
            let ty = obj
                .get_type()
                .name()
                .map(|n| n.to_string())
                .unwrap_or_default();
            let dtype = obj
                .getattr("dtype")
                .map(|d| format!(" of dtype {d}"))
                .unwrap_or_default();
            return Err(value_err(format!(
                "{at}: want a float32 or float64 array of {len} values, got {ty}{dtype}"
            )));
        };
    if shape != [len] {
        return Err(value_err(format!(
            "{at}: want shape ({len},), got {shape:?}"
        )));
    }
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        return Err(value_err(format!(
            "{at}: value {i} is {} (must be finite)",
            values[i]
        )));
    }
    Ok(values)
}

/// An RGB8 image: a uint8 array of shape (H, W, 3); `want` the (H, W) it must have.
pub(crate) fn image(
    obj: &Bound<'_, PyAny>,
    field: &str,
    frame: Option<usize>,
    want: Option<(u32, u32)>,
) -> PyResult<(u32, u32, Vec<u8>)> {
    let at = place(field, frame);
    let a = obj.extract::<PyReadonlyArrayDyn<'_, u8>>().map_err(|_| {
        let dtype = obj
            .getattr("dtype")
            .map(|d| d.to_string())
            .unwrap_or_else(|_| {
                obj.get_type()
                    .name()
                    .map(|n| n.to_string())
                    .unwrap_or_default()
            });
        value_err(format!(
            "{at}: want a uint8 array of shape (H, W, 3), got {dtype}"
        ))
    })?;
    let shape = a.as_array().shape().to_vec();
    if shape.len() != 3 || shape[2] != 3 || shape[0] == 0 || shape[1] == 0 {
        return Err(value_err(format!(
            "{at}: want shape (H, W, 3), got {shape:?}"
        )));
    }
    let (h, w) = (
        u32::try_from(shape[0]).map_err(|_| value_err(format!("{at}: too tall")))?,
        u32::try_from(shape[1]).map_err(|_| value_err(format!("{at}: too wide")))?,
    );
    if let Some((wh, ww)) = want {
        if (h, w) != (wh, ww) {
            return Err(value_err(format!(
                "{at}: image is {h}x{w} (HxW), the camera is declared {wh}x{ww}"
            )));
        }
    }
    Ok((w, h, a.as_array().iter().copied().collect()))
}

/// A (rows, cols) float32 array.
pub(crate) fn matrix<'py>(
    py: Python<'py>,
    rows: usize,
    cols: usize,
    values: Vec<f32>,
) -> PyResult<Bound<'py, PyArray2<f32>>> {
    Array2::from_shape_vec((rows, cols), values)
        .map(|a| a.into_pyarray(py))
        .map_err(crate::joyra_err)
}

/// An (H, W, 3) uint8 array.
pub(crate) fn rgb<'py>(
    py: Python<'py>,
    width: u32,
    height: u32,
    values: Vec<u8>,
) -> PyResult<Bound<'py, PyArray3<u8>>> {
    Array3::from_shape_vec((height as usize, width as usize, 3), values)
        .map(|a| a.into_pyarray(py))
        .map_err(crate::joyra_err)
}
