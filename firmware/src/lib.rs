//! # robocluster-firmware
//!
//! The learned auctioneer of robocluster as `no_std`, allocation-free firmware for a Jetson TX2
//! class aarch64 CPU.
#![no_std]
#![forbid(unsafe_code)]
#![deny(missing_docs)]

#[cfg(test)]
mod tests {
    /// Integer arithmetic the int8 kernels rely on: wrapping i32 accumulation of i8 products
    /// and an arithmetic right shift with rounding give the same bits on every target.
    #[test]
    fn int8_accumulation_is_target_independent() {
        let a: [i8; 8] = [127, -128, 5, -7, 100, -100, 1, 0];
        let b: [i8; 8] = [-128, 127, 3, 9, 50, 50, -1, 77];
        let acc: i32 = a.iter().zip(b.iter()).map(|(&x, &y)| x as i32 * y as i32).sum();
        assert_eq!(acc, -16256 - 16256 + 15 - 63 + 5000 - 5000 - 1);
        let rounded = (acc + (1 << 3)) >> 4;
        assert_eq!(rounded, -2035);
    }
}
