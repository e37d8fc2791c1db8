//! From policy rate to command rate: the goal moves linearly from the previous policy
//! action to the new one over one policy period, so a 30 Hz policy drives a 100 Hz (or
//! faster) `servo_jp` stream without steps.

#[derive(Clone, Debug)]
pub struct Interpolator<const N: usize> {
    from: [f64; N],
    to: [f64; N],
    t0_ns: u64,
    period_ns: u64,
}

impl<const N: usize> Interpolator<N> {
    pub fn new(start: [f64; N], now_ns: u64, period_ns: u64) -> Self {
        Interpolator {
            from: start,
            to: start,
            t0_ns: now_ns,
            period_ns: period_ns.max(1),
        }
    }

    /// A new target arrives at `now_ns`: ramp from where the goal is now to it.
    pub fn retarget(&mut self, to: [f64; N], now_ns: u64) {
        self.from = self.at(now_ns);
        self.to = to;
        self.t0_ns = now_ns;
    }

    /// The goal at `now_ns`; it rests on the target after one period.
    pub fn at(&self, now_ns: u64) -> [f64; N] {
        let s = (now_ns.saturating_sub(self.t0_ns) as f64 / self.period_ns as f64).min(1.0);
        std::array::from_fn(|j| self.from[j] + (self.to[j] - self.from[j]) * s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ramps_over_one_period_and_retargets_from_where_it_is() {
        let mut i = Interpolator::<7>::new([0.0; 7], 1000, 100);
        i.retarget([1.0; 7], 1000);
        assert_eq!(i.at(1000)[0], 0.0);
        assert_eq!(i.at(1025)[3], 0.25);
        assert_eq!(i.at(1100)[6], 1.0);
        assert_eq!(i.at(5000)[6], 1.0);
        // Halfway through, a new target: continue from 0.5, no jump.
        i.retarget([1.0; 7], 1000);
        i.retarget([0.0; 7], 1050);
        assert_eq!(i.at(1050)[0], 0.5);
        assert_eq!(i.at(1100)[0], 0.25);
    }
}
