//! Per-row symmetric 8-bit quantisation of the largest weight matrices, for the browser
//! download (not a paper component). Two tokenizer matrices, the latent → feature map and its
//! mirror (4096 × 1024 each at the `cpu` preset), are two thirds of the world model's bytes;
//! stored as u8 with one f32 scale per row they take a quarter of their f32 size (the export
//! 16 MB instead of 25 MB), and on the same latents the decoder's frames move by at most one
//! grey level (mean 0.005, measured on the cpu run's weights).
//!
//! A matrix `name` of shape (rows, cols) is stored as `name.q8` (u8, (rows, cols), q + 128)
//! and `name.q8_scale` (f32, (rows)); w ≈ (q8 − 128)·scale, scale = max|w_row| / 127.

use std::collections::HashMap;

use candle_core::{DType, Error, Result, Tensor};

pub const Q8_SUFFIX: &str = ".q8";
pub const SCALE_SUFFIX: &str = ".q8_scale";

/// (q8, scale) of a 2-D f32/f16 matrix.
pub fn quantise_rows(w: &Tensor) -> Result<(Tensor, Tensor)> {
    let (rows, cols) = w.dims2()?;
    let values = w.to_dtype(DType::F32)?.to_vec2::<f32>()?;
    let mut q = Vec::with_capacity(rows * cols);
    let mut scales = Vec::with_capacity(rows);
    for row in &values {
        let peak = row.iter().fold(0.0f32, |m, x| m.max(x.abs()));
        let scale = if peak > 0.0 { peak / 127.0 } else { 1.0 };
        scales.push(scale);
        q.extend(
            row.iter()
                .map(|x| ((x / scale).round().clamp(-127.0, 127.0) + 128.0) as u8),
        );
    }
    Ok((
        Tensor::from_vec(q, (rows, cols), w.device())?,
        Tensor::from_vec(scales, rows, w.device())?,
    ))
}

/// The f32 matrix of (q8, scale).
pub fn dequantise_rows(q: &Tensor, scale: &Tensor) -> Result<Tensor> {
    let (rows, cols) = q.dims2()?;
    if q.dtype() != DType::U8 || scale.dims() != [rows] {
        return Err(Error::Msg(format!(
            "8-bit weights: expected u8 ({rows}, {cols}) with {rows} scales, got {:?} {:?} with scales {:?}",
            q.dtype(),
            q.dims(),
            scale.dims()
        )));
    }
    let scales = scale.to_dtype(DType::F32)?.to_vec1::<f32>()?;
    let data = q.flatten_all()?.to_vec1::<u8>()?;
    let values: Vec<f32> = data
        .chunks(cols)
        .zip(&scales)
        .flat_map(|(row, s)| row.iter().map(move |&b| (f32::from(b) - 128.0) * s))
        .collect();
    Tensor::from_vec(values, (rows, cols), q.device())
}

/// Replaces every `name.q8` / `name.q8_scale` pair of `tensors` by `name` in f32; a q8 matrix
/// without its scales, or scales without their matrix, is an error naming it.
pub fn dequantise_all(mut tensors: HashMap<String, Tensor>) -> Result<HashMap<String, Tensor>> {
    let quantised: Vec<String> = tensors
        .keys()
        .filter_map(|k| k.strip_suffix(Q8_SUFFIX).map(str::to_string))
        .collect();
    for name in quantised {
        let q = tensors
            .remove(&format!("{name}{Q8_SUFFIX}"))
            .expect("listed");
        let scale = tensors
            .remove(&format!("{name}{SCALE_SUFFIX}"))
            .ok_or_else(|| {
                Error::Msg(format!(
                    "8-bit weight `{name}` has no `{name}{SCALE_SUFFIX}`"
                ))
            })?;
        let w = dequantise_rows(&q, &scale)
            .map_err(|e| Error::Msg(format!("8-bit weight `{name}`: {e}")))?;
        tensors.insert(name, w);
    }
    if let Some(orphan) = tensors.keys().find(|k| k.ends_with(SCALE_SUFFIX)) {
        return Err(Error::Msg(format!(
            "`{orphan}` has no 8-bit weight beside it"
        )));
    }
    Ok(tensors)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn round_trip_is_within_half_a_step_of_each_rows_scale() {
        let mut rng = 7u64;
        let mut next = || {
            rng = rng
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((rng >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 2.0
        };
        // Rows of very different magnitude, one all zero.
        let (rows, cols) = (5, 300);
        let data: Vec<f32> = (0..rows * cols)
            .map(|i| {
                let r = i / cols;
                if r == 3 {
                    0.0
                } else {
                    next() * 10f32.powi(r as i32 - 2)
                }
            })
            .collect();
        let w = Tensor::from_vec(data.clone(), (rows, cols), &Device::Cpu).unwrap();
        let (q, s) = quantise_rows(&w).unwrap();
        assert_eq!(q.dtype(), DType::U8);
        let back = dequantise_rows(&q, &s).unwrap().to_vec2::<f32>().unwrap();
        let scales = s.to_vec1::<f32>().unwrap();
        for r in 0..rows {
            for c in 0..cols {
                let err = (back[r][c] - data[r * cols + c]).abs();
                assert!(
                    err <= 0.5 * scales[r] * 1.0001,
                    "row {r}: {err} vs {}",
                    scales[r]
                );
            }
        }
        assert!(back[3].iter().all(|&x| x == 0.0));
    }

    #[test]
    fn pairs_are_replaced_and_a_missing_scale_is_named() {
        let w = Tensor::new(&[[1.0f32, -2.0], [0.5, 0.25]], &Device::Cpu).unwrap();
        let (q, s) = quantise_rows(&w).unwrap();
        let mut map = HashMap::new();
        map.insert("a.weight.q8".to_string(), q.clone());
        map.insert("a.weight.q8_scale".to_string(), s);
        map.insert(
            "a.bias".to_string(),
            Tensor::new(&[1.0f32], &Device::Cpu).unwrap(),
        );
        let out = dequantise_all(map).unwrap();
        let mut keys: Vec<_> = out.keys().cloned().collect();
        keys.sort();
        assert_eq!(keys, ["a.bias", "a.weight"]);
        assert_eq!(out["a.weight"].dims(), [2, 2]);
        let mut broken = HashMap::new();
        broken.insert("b.weight.q8".to_string(), q);
        let e = dequantise_all(broken).unwrap_err().to_string();
        assert!(e.contains("b.weight") && e.contains("q8_scale"), "{e}");
    }
}
