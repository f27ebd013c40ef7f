//! Fast approximations of angle functions, for hot loops that need a bin, not full precision.

/// atan2 from a minimax polynomial, far closer than a bin's width and cheaper than libm's: FPFH's
/// histograms only need its bin, and carving only its pixel, and it is the hot spot of both.
pub fn fast_atan2(y: f64, x: f64) -> f64 {
    let (ax, ay) = (x.abs(), y.abs());
    // (0, 0), and NaN, as libm's 0.
    if !(ax > 0.0 || ay > 0.0) {
        return 0.0;
    }
    // A minimax polynomial for atan on [0, 1], then the octant.
    let (r, steep) = if ay > ax { (ax / ay, true) } else { (ay / ax, false) };
    let r2 = r * r;
    let mut a = r
        * (0.999_977_26
            + r2 * (-0.332_623_47
                + r2 * (0.193_543_46 + r2 * (-0.116_432_87 + r2 * (0.052_653_32 + r2 * -0.011_721_20)))));
    if steep {
        a = std::f64::consts::FRAC_PI_2 - a;
    }
    if x < 0.0 {
        a = std::f64::consts::PI - a;
    }
    if y < 0.0 { -a } else { a }
}

#[cfg(test)]
mod tests {
    use super::fast_atan2;

    #[test]
    fn fast_atan2_is_within_1e_5_of_libm_everywhere() {
        let mut worst = 0f64;
        for i in 0..20_000 {
            let angle = i as f64 * 0.003_7 - 37.0;
            for r in [1e-3, 0.7, 5.0] {
                let (y, x) = (r * angle.sin(), r * angle.cos());
                worst = worst.max((fast_atan2(y, x) - y.atan2(x)).abs());
            }
        }
        assert!(worst < 1e-5, "{worst}");
        assert_eq!(fast_atan2(0.0, 0.0), 0.0);
    }
}
