//! Device → host read-backs. A failed one is an error: an empty vector would make codebook usage, the
//! dead-code reset and the evaluation silently work on nothing.

use burn::prelude::*;

use crate::error::{Result, TrainError};

/// The values of a float tensor, row-major.
pub(crate) fn host_f32<const D: usize>(t: Tensor<D>, what: &str) -> Result<Vec<f32>> {
    let expected = t.shape().num_elements();
    let values = t
        .try_into_vec_as::<f32>()
        .map_err(|e| TrainError::Device(format!("{what}: {e:?}")))?;
    check_length(values, expected, what)
}

/// The values of an integer tensor of indices, row-major.
pub(crate) fn host_indices<const D: usize>(t: Tensor<D, Int>, what: &str) -> Result<Vec<u32>> {
    let expected = t.shape().num_elements();
    let values = t
        .try_into_vec_as::<i64>()
        .map_err(|e| TrainError::Device(format!("{what}: {e:?}")))?;
    let values = check_length(values, expected, what)?;
    values
        .into_iter()
        .map(|i| u32::try_from(i).map_err(|_| TrainError::Device(format!("{what}: index {i}"))))
        .collect()
}

fn check_length<T>(values: Vec<T>, expected: usize, what: &str) -> Result<Vec<T>> {
    if values.len() == expected {
        Ok(values)
    } else {
        Err(TrainError::Device(format!(
            "{what}: {} values read back, {expected} expected",
            values.len()
        )))
    }
}
