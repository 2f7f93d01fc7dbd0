//! Image figures of the world model's BEV frames: PSNR (dB) with pixels in [0, 1], the figure
//! of `results/wm/` (reconstruction and open-loop imagination) and of the demo's running score.

/// 10·log10(1 / MSE) for pixels in [0, 1]; an exact match is capped at 100 dB (MSE 1e-10).
pub fn psnr_of_mse(mse: f64) -> f64 {
    10.0 * (1.0 / mse.max(1e-10)).log10()
}

/// The PSNR of two frames of u8 pixels (any layout, the same for both), each read as v / 255.
/// Frames of different sizes are an error, not a figure.
pub fn psnr_u8(a: &[u8], b: &[u8]) -> Result<f64, String> {
    if a.len() != b.len() || a.is_empty() {
        return Err(format!(
            "psnr: frames of {} and {} pixel values cannot be compared",
            a.len(),
            b.len()
        ));
    }
    let sum: f64 = a
        .iter()
        .zip(b)
        .map(|(&x, &y)| {
            let d = (f64::from(x) - f64::from(y)) / 255.0;
            d * d
        })
        .sum();
    Ok(psnr_of_mse(sum / a.len() as f64))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn psnr_has_its_textbook_values() {
        // A uniform error of 0.1 (25.5 of 255) is 20 dB; one of 0.01 is 40 dB.
        assert!((psnr_of_mse(0.01) - 20.0).abs() < 1e-12);
        assert!((psnr_of_mse(1e-4) - 40.0).abs() < 1e-12);
        assert_eq!(psnr_of_mse(0.0), 100.0);
        let a = vec![0u8; 300];
        let b = vec![51u8; 300]; // 0.2 everywhere: MSE 0.04, 13.98 dB
        assert!((psnr_u8(&a, &b).unwrap() - 13.979_400_086_720_377).abs() < 1e-9);
        assert!(psnr_u8(&a, &b[..299]).unwrap_err().contains("300 and 299"));
    }
}
