//! The energy model (III-C, eqs. 11 and 12).
//!
//! Units (the paper leaves them open, docs/model.md says why): `rho` is the CPU+GPU use rate
//! in percent (0..100), `omega` the number of jobs the USV runs (each one costs WiFi), `nu`
//! the USV's speed in km/h. Powers are in milliwatts, energies in watt-hours.

/// Eq. 11: power of the embedded computing resources alone, `C_C(rho)`, in mW.
///
/// `C_C(rho) = 0.68 rho^2 + 42.62 rho + 1485.93`
pub fn computing_power_mw(rho: f64) -> f64 {
    0.68 * rho * rho + 42.62 * rho + 1485.93
}

/// Eq. 12: the USV's whole power `C_T(rho, omega, nu)` in mW: computing, WiFi linear in the
/// number of jobs, sensors, and the Heron's engine, exponential in speed.
///
/// `C_T = 0.68 rho^2 + 42.62 rho + 1000 omega + 3485.93 + 22.918 e^(1.127 nu)`
pub fn power_mw(rho: f64, omega: f64, nu: f64) -> f64 {
    power_mw_with_engine(rho, omega, engine_power_mw(nu))
}

/// Eq. 12's engine term alone, `22.918 e^(1.127 nu)` in mW at `nu` km/h.
///
/// A mission's USVs move at one of three speeds (cruise, exploration, rescue; Table VI), so
/// the simulator computes this term once per speed and hands it to [`power_mw_with_engine`]:
/// the exponential was 8 % of a static mission's time.
pub fn engine_power_mw(nu: f64) -> f64 {
    22.918 * libm::exp(1.127 * nu)
}

/// Eq. 12 with its engine term already computed (`engine_mw`, from [`engine_power_mw`]):
/// the same operations in the same order as [`power_mw`], so the same bits.
pub fn power_mw_with_engine(rho: f64, omega: f64, engine_mw: f64) -> f64 {
    0.68 * rho * rho + 42.62 * rho + 1000.0 * omega + 3485.93 + engine_mw
}

/// Energy in Wh drawn at `power_mw` for `minutes` (one iteration is 3 minutes, Table VI).
pub fn energy_wh(power_mw: f64, minutes: f64) -> f64 {
    power_mw / 1000.0 * minutes / 60.0
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    #[test]
    fn eq11_by_hand() {
        // rho = 0: the constant. rho = 50: 0.68*2500 + 42.62*50 + 1485.93 = 1700 + 2131 + 1485.93.
        assert_eq!(computing_power_mw(0.0), 1485.93);
        assert!(close(computing_power_mw(50.0), 5316.93, 1e-9));
        // rho = 100: 6800 + 4262 + 1485.93 = 12547.93 mW, the TX2's top range.
        assert!(close(computing_power_mw(100.0), 12547.93, 1e-9));
    }

    #[test]
    fn eq12_by_hand() {
        // At rest, idle: 3485.93 + 22.918 * e^0 = 3508.848 mW.
        assert!(close(power_mw(0.0, 0.0, 0.0), 3508.848, 1e-9));
        // rho = 30 %, 2 jobs, 6 km/h: 612 + 1278.6 + 2000 + 3485.93 + 22.918 e^6.762.
        // e^6.762 = 864.3717... -> 22.918 * 864.3717 = 19809.61 mW.
        let p = power_mw(30.0, 2.0, 6.0);
        assert!(
            close(p, 612.0 + 1278.6 + 2000.0 + 3485.93 + 19809.61, 0.01),
            "{p}"
        );
        // 7 km/h engine term alone: 22.918 e^7.889 = 61.14 W (NOTES.md says 61 W).
        let engine7 = power_mw(0.0, 0.0, 7.0) - 3485.93;
        assert!(close(engine7, 61_140.06, 0.01), "{engine7}");
    }

    #[test]
    fn eq12_in_two_parts_is_the_one_expression_bit_for_bit() {
        // Eq. 12 as one expression, as the paper writes it (and as `power_mw` was until the
        // engine term was split out): the split must not move a bit, or every mission moves.
        let one = |rho: f64, omega: f64, nu: f64| {
            0.68 * rho * rho
                + 42.62 * rho
                + 1000.0 * omega
                + 3485.93
                + 22.918 * libm::exp(1.127 * nu)
        };
        for (rho, omega, nu) in [
            (30.0, 2.0, 6.0),
            (0.0, 0.0, 0.0),
            (71.3, 5.0, 7.4),
            (99.9, 7.0, 3.3),
        ] {
            assert_eq!(
                power_mw(rho, omega, nu).to_bits(),
                one(rho, omega, nu).to_bits()
            );
        }
        // By hand: 0.68*900 + 42.62*30 + 2000 + 3485.93 = 7376.53 mW without the engine.
        assert!(close(power_mw_with_engine(30.0, 2.0, 0.0), 7376.53, 1e-9));
        assert!(close(engine_power_mw(6.0), 19_809.61, 0.01));
    }

    #[test]
    fn energy_per_iteration() {
        // 20 W for one 3-minute iteration is 1 Wh.
        assert!(close(energy_wh(20_000.0, 3.0), 1.0, 1e-12));
    }
}
