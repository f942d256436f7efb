//! The reference training pipeline writes range images to 8-bit PNG (`cv2.imwrite` of the float
//! image) and reads them back; the network is trained on such images. OpenCV's conversion is
//! `saturate_cast<uchar>`: round half to even, clamp to 0..=255, so empty pixels (-1) become 0.

/// Applies the PNG round trip in place.
pub fn png8(data: &mut [f32]) {
    for v in data {
        *v = png8_value(*v);
    }
}

/// One pixel of the PNG round trip.
///
/// ```
/// use overlapd::scan::png8::png8_value;
/// assert_eq!(png8_value(2.5), 2.0); // half to even, as OpenCV's saturate_cast
/// assert_eq!(png8_value(3.5), 4.0);
/// assert_eq!(png8_value(-1.0), 0.0); // empty pixels
/// assert_eq!(png8_value(300.0), 255.0);
/// ```
#[inline]
pub fn png8_value(v: f32) -> f32 {
    if v.is_nan() {
        return 0.0;
    }
    v.round_ties_even().clamp(0.0, 255.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rounds_half_to_even_and_clamps() {
        let mut d = vec![-1.0, 0.5, 1.5, 2.5, 2.4999, 254.5, 255.5, 300.0, 79.99];
        png8(&mut d);
        assert_eq!(d, vec![0.0, 0.0, 2.0, 2.0, 2.0, 254.0, 255.0, 255.0, 80.0]);
    }
}
