//! Mission [`Settings`] from the fuzz input, and their writer (for seeds).
//!
//! # Input layout
//!
//! ```text
//! usvs            u8: 0xFF = usize::MAX, else % (MAX_USVS + 3)       (0 and 33, 34 are invalid)
//! battery_wh      value on 1000        iteration_minutes value on 10
//! max_workers     u8: 0xFF = usize::MAX, else % (MAX_WORKERS + 3)
//! task_iterations, auction_every   small: u8 b < 0xF0: b % 12, else a raw u32 follows
//! mu1, mu2        values on 0.1        lambda_p, lambda_m values on 2
//! task_set        u8 (TaskSet::from_number; anything but 1..=3 falls back to (b % 3) + 1)
//! server_cpu, server_mem, p_none       values on 1
//! min_workers     u8 like max_workers
//! path_need_per_job, merge_need_per_task  values on 0.2    effect_scale value on 1
//! hazard_min, hazard_max, density_min, density_max        values on 1
//! speed_exploration_kmh, speed_rescue_kmh, speed_cruise_kmh values on 25 (above 20 is invalid)
//! max_iterations  u16 v: 0xFFFF = a raw u32 follows, else v
//! flags           u8: bit 0 workers_follow_path, bit 1 relative_thresholds,
//!                 bit 2 p_none_as_weight, bit 3 effect_reading printed (else scaled),
//!                 bit 4 area_slowdown divide (else exponent), bit 5 area_view exact
//!                 (else last_heard); local_cpu and local_cpu_path keep the paper's values
//! ```
//!
//! Values are [`Reader::value`]: mostly in `[0, scale]`, sometimes NaN, infinite, negative
//! or huge. What follows the settings is the mission's driver (see
//! [`crate::targets::mission_settings`]).

use robocluster_shared::settings::{
    AreaSlowdown, AreaView, EffectReading, Settings, TaskSet, MAX_USVS, MAX_WORKERS,
};

use crate::bytes::{Reader, Writer};

fn small_count(r: &mut Reader<'_>, max: usize) -> usize {
    match r.u8() {
        0xFF => usize::MAX,
        b => usize::from(b) % (max + 3),
    }
}

fn small_u32(r: &mut Reader<'_>) -> u32 {
    match r.u8() {
        b if b < 0xF0 => u32::from(b) % 12,
        _ => r.u32(),
    }
}

/// Reads settings (module docs for the layout).
pub fn read_settings(r: &mut Reader<'_>) -> Settings {
    let usvs = small_count(r, MAX_USVS);
    let battery_wh = r.value(1000.0);
    let iteration_minutes = r.value(10.0);
    let max_workers = small_count(r, MAX_WORKERS);
    let task_iterations = small_u32(r);
    let auction_every = small_u32(r);
    let mu1 = r.value(0.1);
    let mu2 = r.value(0.1);
    let lambda_p = r.value(2.0);
    let lambda_m = r.value(2.0);
    let set = r.u8();
    let task_set = TaskSet::from_number(set)
        .or_else(|_| TaskSet::from_number(set % 3 + 1))
        .expect("1..=3 is a task set");
    let server_cpu = r.value(1.0);
    let server_mem = r.value(1.0);
    let p_none = r.value(1.0);
    let min_workers = small_count(r, MAX_WORKERS);
    let path_need_per_job = r.value(0.2);
    let merge_need_per_task = r.value(0.2);
    let effect_scale = r.value(1.0);
    let hazard_min = r.value(1.0);
    let hazard_max = r.value(1.0);
    let density_min = r.value(1.0);
    let density_max = r.value(1.0);
    let speed_exploration_kmh = r.value(25.0);
    let speed_rescue_kmh = r.value(25.0);
    let speed_cruise_kmh = r.value(25.0);
    let max_iterations = match r.u16() {
        0xFFFF => r.u32(),
        v => u32::from(v),
    };
    let flags = r.u8();
    Settings {
        usvs,
        battery_wh,
        iteration_minutes,
        max_workers,
        task_iterations,
        auction_every,
        mu1,
        mu2,
        lambda_p,
        lambda_m,
        task_set,
        server_cpu,
        server_mem,
        p_none,
        min_workers,
        path_need_per_job,
        merge_need_per_task,
        effect_scale,
        hazard_min,
        hazard_max,
        density_min,
        density_max,
        speed_exploration_kmh,
        speed_rescue_kmh,
        speed_cruise_kmh,
        max_iterations,
        workers_follow_path: flags & 1 != 0,
        relative_thresholds: flags & 2 != 0,
        p_none_as_weight: flags & 4 != 0,
        effect_reading: if flags & 8 != 0 {
            EffectReading::Printed
        } else {
            EffectReading::Scaled
        },
        area_slowdown: if flags & 16 != 0 {
            AreaSlowdown::Divide
        } else {
            AreaSlowdown::Exponent
        },
        area_view: if flags & 32 != 0 {
            AreaView::Exact
        } else {
            AreaView::LastHeard
        },
        ..Settings::paper(task_set)
    }
}

fn write_small_count(w: &mut Writer, n: usize) {
    // Small counts are written as themselves (they are below MAX + 3).
    w.u8(if n == usize::MAX { 0xFF } else { n as u8 });
}

fn write_small_u32(w: &mut Writer, v: u32) {
    if v < 12 {
        w.u8(v as u8);
    } else {
        w.u8(0xF0);
        w.u32(v);
    }
}

/// Writes `s` in the layout [`read_settings`] reads (for seeds).
pub fn write_settings(w: &mut Writer, s: &Settings) {
    write_small_count(w, s.usvs);
    w.value(s.battery_wh, 1000.0);
    w.value(s.iteration_minutes, 10.0);
    write_small_count(w, s.max_workers);
    write_small_u32(w, s.task_iterations);
    write_small_u32(w, s.auction_every);
    w.value(s.mu1, 0.1);
    w.value(s.mu2, 0.1);
    w.value(s.lambda_p, 2.0);
    w.value(s.lambda_m, 2.0);
    w.u8(s.task_set.number());
    w.value(s.server_cpu, 1.0);
    w.value(s.server_mem, 1.0);
    w.value(s.p_none, 1.0);
    write_small_count(w, s.min_workers);
    w.value(s.path_need_per_job, 0.2);
    w.value(s.merge_need_per_task, 0.2);
    w.value(s.effect_scale, 1.0);
    w.value(s.hazard_min, 1.0);
    w.value(s.hazard_max, 1.0);
    w.value(s.density_min, 1.0);
    w.value(s.density_max, 1.0);
    w.value(s.speed_exploration_kmh, 25.0);
    w.value(s.speed_rescue_kmh, 25.0);
    w.value(s.speed_cruise_kmh, 25.0);
    if s.max_iterations < 0xFFFF {
        w.u16(s.max_iterations as u16);
    } else {
        w.u16(0xFFFF);
        w.u32(s.max_iterations);
    }
    w.u8(u8::from(s.workers_follow_path)
        | (u8::from(s.relative_thresholds) << 1)
        | (u8::from(s.p_none_as_weight) << 2)
        | (u8::from(s.effect_reading == EffectReading::Printed) << 3)
        | (u8::from(s.area_slowdown == AreaSlowdown::Divide) << 4)
        | (u8::from(s.area_view == AreaView::Exact) << 5));
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_settings_round_trip() {
        for set in [TaskSet::Set1, TaskSet::Set2, TaskSet::Set3] {
            let s = Settings::paper(set);
            let mut w = Writer::new();
            write_settings(&mut w, &s);
            let back = read_settings(&mut Reader::new(&w.bytes));
            assert_eq!(back, s);
        }
    }
}
