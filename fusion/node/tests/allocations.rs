//! The per-step work of the fusion process allocates nothing on the heap: counted with a
//! counting global allocator around the runner (push + step) on a realistic input stream.

use shm_types::alloc::{CountingAllocator, allocations};
use shm_types::{FlowSample, GnssFix, MagSample, Message, WheelOdom};

#[global_allocator]
static A: CountingAllocator = CountingAllocator;

use agriloc_fusion::FusionConfig;
use agriloc_fusion_node::runner::{FusionRunner, Trigger};

#[test]
fn steps_do_not_allocate() {
    let mut r = FusionRunner::new(FusionConfig::default()).unwrap();
    let t0: u64 = 10_000_000_000;
    let mut worst = 0u64;
    let mut steps_allocating = 0u32;
    for k in 0..5000u64 {
        let t = t0 + k * 4_000_000;
        let mut f = FlowSample::zeroed();
        f.header.t_meas_ns = t;
        f.header.seq = k;
        f.header.producer_pid = 1;
        f.integration_us = 4000;
        f.frame_count = 2;
        f.quality = 180;
        f.ground_distance_m = 0.3;
        f.velocity_body_mps = [0.5, 0.0];
        let before = allocations();
        if k % 50 == 0 {
            let mut g = GnssFix::zeroed();
            g.header.t_meas_ns = t;
            g.header.seq = k / 50;
            g.header.producer_pid = 2;
            g.flags = GnssFix::FLAG_ENU_VALID | GnssFix::FLAG_GNSS_FIX_OK;
            g.fix_type = 3;
            g.carr_soln = 2;
            g.num_sv = 16;
            g.h_acc_m = 0.003;
            g.v_acc_m = 0.006;
            g.p_dop = 1.2;
            g.enu_m = [0.5 * (k as f64 * 0.004), 0.0, 0.0];
            r.push_gnss(&g);
        }
        if k % 3 == 0 {
            let mut m = MagSample::zeroed();
            m.header.t_meas_ns = t;
            m.header.seq = k / 3;
            m.header.producer_pid = 3;
            m.flags = MagSample::FLAG_CALIBRATED;
            m.field_calibrated = [0.43, 0.0, 0.9];
            m.field_norm = 1.0;
            r.push_mag(&m);
        }
        if k % 40 == 0 {
            let mut o = WheelOdom::zeroed();
            o.header.t_meas_ns = t;
            o.header.seq = k / 40;
            o.header.producer_pid = 4;
            o.speed_mps = 0.5;
            o.interval_ns = 160_000_000;
            o.metres_per_edge = 0.078;
            r.push_odom(&o);
        }
        r.push_flow(&f);
        let _pose = r.step(
            t,
            Trigger::Flow {
                t_meas_ns: t,
                t_recv_ns: t + 50_000,
            },
        );
        let n = allocations() - before;
        if n > 0 {
            steps_allocating += 1;
            worst = worst.max(n);
        }
    }
    assert_eq!(
        steps_allocating, 0,
        "{steps_allocating} of 5000 steps allocated (worst {worst})"
    );
}
