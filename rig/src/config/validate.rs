//! The checks of a scenario's shared sections, one method per section: ranges, rate
//! divisibility and physical consistency, each error naming its key, its value and what is
//! allowed.

use super::*;

impl<O, I> Scenario<O, I> {
    /// Checks the shared sections: ranges, rate divisibility and physical consistency.
    pub fn validate(&self) -> std::result::Result<(), ConfigError> {
        self.validate_hosts()?;
        self.validate_timing()?;
        self.validate_vehicle()?;
        self.reference.validate()?;
        self.validate_failsafe()?;
        self.validate_air()?;
        self.validate_sensing()?;
        self.validate_faults()?;
        if let Some(r) = &self.record {
            r.validate(self.rates.plant_hz)?;
        }
        Ok(())
    }

    /// `[live]` and `[hosts]`: the addresses, and what a run across hosts cannot be.
    fn validate_hosts(&self) -> std::result::Result<(), ConfigError> {
        if let Some(live) = &self.live {
            live.socket_addr()?;
        }
        if let Some(hosts) = &self.hosts {
            hosts.validate()?;
            if self.bridge.is_some() {
                return Err(bad(
                    "hosts",
                    "a [hosts] section",
                    "no [hosts] with a [bridge] (the bridge reaches other computers over MAVLink)",
                ));
            }
            if self.run.mode == Mode::Lockstep {
                return Err(bad("run.mode", "\"lockstep\"", LOCKSTEP_ACROSS_HOSTS));
            }
        }
        Ok(())
    }

    /// `[run]`, `[rates]`, `[realtime]` and `[lockstep]`: the duration and the rates a whole
    /// number of steps of one another, the realtime phases and waits within their periods.
    fn validate_timing(&self) -> std::result::Result<(), ConfigError> {
        let r = &self.run;
        if !(r.duration_s.is_finite() && r.duration_s > 0.0 && r.duration_s <= 3600.0) {
            return Err(bad("run.duration_s", r.duration_s, "(0, 3600] s"));
        }
        let rt = &self.rates;
        if !(100..=10_000).contains(&rt.plant_hz) {
            return Err(bad("rates.plant_hz", rt.plant_hz, "[100, 10000] Hz"));
        }
        if 1_000_000_000 % rt.plant_hz != 0 {
            return Err(bad(
                "rates.plant_hz",
                rt.plant_hz,
                "a rate whose period is a whole number of ns",
            ));
        }
        if rt.inner_hz == 0 || !rt.plant_hz.is_multiple_of(rt.inner_hz) {
            return Err(bad(
                "rates.inner_hz",
                rt.inner_hz,
                "a rate > 0 that divides rates.plant_hz",
            ));
        }
        if rt.outer_hz == 0 || !rt.plant_hz.is_multiple_of(rt.outer_hz) || rt.outer_hz > rt.inner_hz
        {
            return Err(bad(
                "rates.outer_hz",
                rt.outer_hz,
                "a rate > 0 that divides rates.plant_hz and is at most rates.inner_hz",
            ));
        }
        if !rt.inner_hz.is_multiple_of(rt.outer_hz) {
            // The inner loop reads a setpoint on its own ticks only: with an outer period that is
            // not a whole number of inner periods, which setpoint an inner tick sees depends on
            // how the processes happen to be scheduled, and lockstep runs are not repeatable.
            return Err(bad(
                "rates.outer_hz",
                rt.outer_hz,
                "a rate that divides rates.inner_hz (the outer period a whole number of inner periods)",
            ));
        }
        let steps = r.duration_s * f64::from(rt.plant_hz);
        if (steps - steps.round()).abs() > 1e-6 {
            return Err(bad(
                "run.duration_s",
                r.duration_s,
                "a whole number of plant steps",
            ));
        }
        let re = &self.realtime;
        let inner_period_us = 1_000_000 / u64::from(rt.inner_hz);
        let outer_period_us = 1_000_000 / u64::from(rt.outer_hz);
        if re.inner_phase_us >= inner_period_us {
            return Err(bad(
                "realtime.inner_phase_us",
                re.inner_phase_us,
                "below the inner period",
            ));
        }
        if re.outer_phase_us >= outer_period_us {
            return Err(bad(
                "realtime.outer_phase_us",
                re.outer_phase_us,
                "below the outer period",
            ));
        }
        let plant_period_us = 1_000_000 / u64::from(rt.plant_hz);
        if re.plant_command_wait_us + re.start_tolerance_us >= plant_period_us {
            return Err(bad(
                "realtime.plant_command_wait_us",
                re.plant_command_wait_us,
                "below the plant period minus realtime.start_tolerance_us",
            ));
        }
        if !(1..=5000).contains(&re.start_delay_ms) {
            return Err(bad(
                "realtime.start_delay_ms",
                re.start_delay_ms,
                "[1, 5000] ms",
            ));
        }
        if !(0..=99).contains(&re.fifo_priority) {
            return Err(bad(
                "realtime.fifo_priority",
                re.fifo_priority,
                "[0, 99] (0: SCHED_OTHER)",
            ));
        }
        if !(10..=600_000).contains(&self.lockstep.answer_timeout_ms) {
            return Err(bad(
                "lockstep.answer_timeout_ms",
                self.lockstep.answer_timeout_ms,
                "[10, 600000] ms",
            ));
        }
        Ok(())
    }

    /// `[vehicle]` and `[initial]`: a vehicle that can hover, starting from a finite state on or
    /// above the ground.
    fn validate_vehicle(&self) -> std::result::Result<(), ConfigError> {
        let v = &self.vehicle;
        finite_in(
            "vehicle.mass_kg",
            v.mass_kg,
            f64::MIN_POSITIVE,
            100.0,
            "(0, 100] kg",
        )?;
        finite_in(
            "vehicle.gravity_m_s2",
            v.gravity_m_s2,
            f64::MIN_POSITIVE,
            20.0,
            "(0, 20] m/s²",
        )?;
        for (i, axis) in ["x", "y", "z"].iter().enumerate() {
            positive(
                &format!("vehicle.inertia_kg_m2[{i}] (I{axis}{axis})"),
                v.inertia_kg_m2[i],
            )?;
        }
        finite_in(
            "vehicle.arm_length_m",
            v.arm_length_m,
            f64::MIN_POSITIVE,
            5.0,
            "(0, 5] m",
        )?;
        positive("vehicle.thrust_coeff_n_s2", v.thrust_coeff_n_s2)?;
        positive("vehicle.drag_coeff_nm_s2", v.drag_coeff_nm_s2)?;
        finite_in(
            "vehicle.rotor_inertia_kg_m2",
            v.rotor_inertia_kg_m2,
            0.0,
            1.0,
            "[0, 1] kg m²",
        )?;
        finite_in(
            "vehicle.motor_time_constant_s",
            v.motor_time_constant_s,
            0.0,
            1.0,
            "[0, 1] s",
        )?;
        finite_in(
            "vehicle.min_rotor_speed_rad_s",
            v.min_rotor_speed_rad_s,
            0.0,
            f64::MAX,
            "≥ 0 rad/s",
        )?;
        let hover = v.hover_rotor_speed_rad_s();
        if !(v.max_rotor_speed_rad_s.is_finite() && v.max_rotor_speed_rad_s > hover) {
            return Err(bad(
                "vehicle.max_rotor_speed_rad_s",
                v.max_rotor_speed_rad_s,
                &format!(
                    "above the hover speed {hover:.1} rad/s (maximum thrust must exceed the weight)"
                ),
            ));
        }
        if v.min_rotor_speed_rad_s >= hover {
            return Err(bad(
                "vehicle.min_rotor_speed_rad_s",
                v.min_rotor_speed_rad_s,
                &format!("below the hover speed {hover:.1} rad/s"),
            ));
        }
        let i = &self.initial;
        if !i
            .position_m
            .iter()
            .chain(&i.velocity_m_s)
            .chain(&i.attitude_rpy_deg)
            .all(|x| x.is_finite())
        {
            return Err(bad("initial", "non-finite value", "finite numbers"));
        }
        if i.position_m[2] < 0.0 {
            return Err(bad(
                "initial.position_m[2]",
                i.position_m[2],
                "≥ 0 m (the ground is z = 0)",
            ));
        }
        finite_in(
            "initial.rotor_speed_rad_s",
            i.rotor_speed_rad_s,
            v.min_rotor_speed_rad_s,
            v.max_rotor_speed_rad_s,
            "within [vehicle.min_rotor_speed_rad_s, vehicle.max_rotor_speed_rad_s]",
        )?;
        Ok(())
    }

    /// `[failsafe]`: the staleness timeouts.
    fn validate_failsafe(&self) -> std::result::Result<(), ConfigError> {
        let fs = &self.failsafe;
        if !(1..=10_000).contains(&fs.setpoint_timeout_ms) {
            return Err(bad(
                "failsafe.setpoint_timeout_ms",
                fs.setpoint_timeout_ms,
                "[1, 10000] ms",
            ));
        }
        if !(1..=10_000).contains(&fs.command_timeout_ms) {
            return Err(bad(
                "failsafe.command_timeout_ms",
                fs.command_timeout_ms,
                "[1, 10000] ms",
            ));
        }
        Ok(())
    }

    /// `[wind]`, `[mismatch]`, `[air]` and `[drag]`: the disturbances and the model errors.
    fn validate_air(&self) -> std::result::Result<(), ConfigError> {
        let w = &self.wind;
        for i in 0..3 {
            finite_in(
                &format!("wind.amplitude_n[{i}]"),
                w.amplitude_n[i],
                0.0,
                1e3,
                "[0, 1000] N",
            )?;
            finite_in(
                &format!("wind.frequency_hz[{i}]"),
                w.frequency_hz[i],
                0.0,
                1e3,
                "[0, 1000] Hz",
            )?;
            finite_in(
                &format!("wind.phase_rad[{i}]"),
                w.phase_rad[i],
                -1e3,
                1e3,
                "a finite phase in rad",
            )?;
        }
        if let Some(m) = &self.mismatch {
            for (key, v) in [
                ("mismatch.mass_scale", m.mass_scale),
                ("mismatch.inertia_scale", m.inertia_scale),
                ("mismatch.thrust_coeff_scale", m.thrust_coeff_scale),
            ] {
                finite_in(key, v, 0.5, 2.0, "[0.5, 2]")?;
            }
        }
        if let Some(a) = &self.air {
            a.validate()?;
        }
        if let Some(d) = &self.drag {
            d.validate()?;
        }
        Ok(())
    }

    /// `[sensing]` and `[estimator]`: what the loops fly on, one source of noise at a time.
    fn validate_sensing(&self) -> std::result::Result<(), ConfigError> {
        if let Some(sn) = &self.sensing {
            sn.validate(self.rates.plant_period_ns())?;
        }
        if let Some(e) = &self.estimator {
            e.validate()?;
            if e.kind == EstimatorKind::Eskf && self.bridge.is_some() {
                return Err(bad(
                    "estimator.kind",
                    "\"eskf\"",
                    "\"truth\" with [bridge] (the autopilot behind the bridge runs its own estimator)",
                ));
            }
            if e.kind == EstimatorKind::Eskf && self.sensing.is_some() {
                return Err(bad(
                    "estimator.kind",
                    "\"eskf\"",
                    "\"truth\" with [sensing] (the filter flies on its own sensors: drop one of the two)",
                ));
            }
        }
        Ok(())
    }

    /// `[supervision]` and `[[inject]]`: the restart policies and the injected faults.
    fn validate_faults(&self) -> std::result::Result<(), ConfigError> {
        let sv = &self.supervision;
        if sv.plant.restart != Restart::Never {
            return Err(bad(
                "supervision.plant.restart",
                "\"on-failure\"",
                "\"never\" (the plant is the rig's clock)",
            ));
        }
        for (key, p) in [("inner", sv.inner), ("outer", sv.outer)] {
            if p.max_restarts > 100 {
                return Err(bad(
                    &format!("supervision.{key}.max_restarts"),
                    p.max_restarts,
                    "[0, 100]",
                ));
            }
        }
        for (n, i) in self.inject.iter().enumerate() {
            if i.process == ProcessKind::Bridge {
                return Err(bad(
                    &format!("inject[{n}].process"),
                    "\"bridge\"",
                    "\"plant\", \"inner-loop\" or \"outer-loop\"",
                ));
            }
            match (i.fault, i.busy_us) {
                (Fault::Overrun, Some(us)) if (1..=1_000_000).contains(&us) => {}
                (Fault::Overrun, v) => {
                    return Err(bad(
                        &format!("inject[{n}].busy_us"),
                        format!("{v:?}"),
                        "[1, 1000000] µs (required for fault = \"overrun\")",
                    ));
                }
                (Fault::NanOutput, None) => {}
                (Fault::NanOutput, Some(us)) => {
                    return Err(bad(
                        &format!("inject[{n}].busy_us"),
                        us,
                        "absent for fault = \"nan-output\"",
                    ));
                }
            }
        }
        Ok(())
    }
}
