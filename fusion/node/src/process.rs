//! The fusion process: wakes on each flow sample (the 250 Hz heartbeat), falls back to a 4 ms
//! CLOCK_MONOTONIC timer when flow is absent, drains every subscriber, feeds the core through
//! [`FusionRunner`], publishes the pose, and measures every hop.
//!
//! The loop waits on its listeners' file descriptors with an allocation-free epoll set, and
//! counts heap allocations around its per-step work (reported in health; the target is zero).

use core::time::Duration;

use agriloc_fusion::FusionConfig;
use shm_types::alloc::allocations;
use shm_types::clock::{TimerFd, monotonic_ns, stop_requested};
use shm_types::latency::LatencyHistogram;
use shm_types::poller::Poller;
use shm_types::service::{FLOW, GNSS, MAG, ODOM, POSE};
use shm_types::{
    Backend, FlowSample, FusedPose, Health, HealthReporter, Ipc, LinkEvent, Message, Namespace,
    Role, Subscriber,
};

use crate::FusionArgs;
use crate::runner::{FusionRunner, Trigger};

const TOKEN_TIMER: u64 = 0;
const TOKEN_FLOW: u64 = 1;
const TOKEN_GNSS: u64 = 2;
const TOKEN_MAG: u64 = 3;
const TOKEN_ODOM: u64 = 4;

/// Fallback: without flow for this long, the timer takes over at 4 ms.
const FLOW_SILENCE_NS: u64 = 8_000_000;
const TICK: Duration = Duration::from_millis(4);
/// Most flow samples handled in one wake-up (more means fusion fell far behind).
const MAX_TRIGGERS: usize = 64;
/// A flow sample stamped later than this after its own arrival (one clock for every process)
/// steps nothing: it is still offered to the core, which refuses what is too far ahead.
const MAX_TRIGGER_AHEAD_NS: u64 = 10_000_000;

/// Per-sensor receive statistics and hop histograms.
struct Hop {
    received: u64,
    /// Heap allocations made inside iceoryx2's `receive()` (it sets up a connection to a new
    /// publisher there); attributed by call site, apart from fusion's own (zero) allocations.
    receive_allocs: u64,
    pub_to_recv: LatencyHistogram,
    meas_to_recv: LatencyHistogram,
}

impl Hop {
    fn new(name: &str) -> Self {
        Self {
            received: 0,
            pub_to_recv: LatencyHistogram::new(&format!("{name}.pub_to_recv")),
            meas_to_recv: LatencyHistogram::new(&format!("{name}.meas_to_recv")),
            receive_allocs: 0,
        }
    }
    fn record<T: Message>(&mut self, s: &T, t_recv: u64) {
        self.received += 1;
        let h = s.header();
        self.pub_to_recv.record_between(h.t_pub_ns, t_recv);
        self.meas_to_recv.record_between(h.t_meas_ns, t_recv);
    }
}

/// Reads the `[fusion]` table of `--config` and applies `key=value` overrides.
pub fn load_config(
    args: &FusionArgs,
) -> Result<FusionConfig, agriloc_scenario::config::ConfigError> {
    let overrides = agriloc_scenario::config::parse_pairs(&args.settings)?;
    match &args.config {
        Some(path) => crate::config::fusion_config_file(path, overrides),
        None => {
            crate::config::fusion_config(agriloc_scenario::config::COMMAND_LINE, None, overrides)
        }
    }
}

pub fn run(args: &FusionArgs) -> Result<(), String> {
    shm_types::alloc::enable_trace_from_env();
    let config = load_config(args).map_err(|e| e.to_string())?;
    let ns = Namespace::resolve(args.ns.as_deref())?;
    let ipc = Ipc::open(&ns, Role::Fusion).map_err(|e| e.to_string())?;
    let e = |e: shm_types::IpcError| e.to_string();
    // Resume from the predecessor's kept state if there is a usable one (a warm start).
    let mut start = crate::warm::decide_start(&ipc, &config);
    let warm_runner = start
        .resume
        .as_ref()
        .map(|(_, w)| FusionRunner::warm_start(config.clone(), w));
    let mut runner = match warm_runner {
        Some(Ok(r)) => r,
        Some(Err(why)) => {
            // Refused by the core: start cold (exiting would only restart into the same state).
            start.resume = None;
            start.reason = format!("cold start: the kept state is refused: {why}");
            FusionRunner::new(config.clone())?
        }
        None => FusionRunner::new(config.clone())?,
    };
    // Queues hold > 1 s of each stream at its rate: fusion never loses input to a hiccup. A
    // warm start also takes each stream's history (≥ 4 s): the inputs published while no fusion
    // ran, fused in one catch-up step instead of predicting blind across the gap (what the
    // predecessor had consumed is dropped by the runner).
    let warm_started = start.resume.is_some();
    let sub = |spec_buffer: usize, history: usize| {
        if warm_started {
            (history.max(spec_buffer), history)
        } else {
            (spec_buffer, 1)
        }
    };
    let (b, h) = sub(32, GNSS.qos.history);
    let gnss = ipc.subscriber_with_history(&GNSS, b, h).map_err(e)?;
    let (b, h) = sub(256, FLOW.qos.history);
    let flow = ipc.subscriber_with_history(&FLOW, b, h).map_err(e)?;
    let (b, h) = sub(128, MAG.qos.history);
    let mag = ipc.subscriber_with_history(&MAG, b, h).map_err(e)?;
    let (b, h) = sub(128, ODOM.qos.history);
    let odom = ipc.subscriber_with_history(&ODOM, b, h).map_err(e)?;
    let mut pose_pub = ipc.publisher(&POSE, Backend::Derived).map_err(e)?;
    let mut health = HealthReporter::new(&ipc, Backend::Derived).map_err(e)?;
    // Who this process is comes first: the report has 64 counter slots, taken in the order
    // counters are first set, and the per-source ones (late inputs) can fill it.
    health.set_counter("warm_start", i64::from(warm_started));
    health.set_counter("generation", i64::from(start.generation));
    health.set_counter("warm_history_dropped", 0);

    let timer = TimerFd::new().map_err(|e| format!("timerfd: {e}"))?;
    timer
        .arm_at(monotonic_ns() + FLOW_SILENCE_NS, TICK)
        .map_err(|e| format!("timerfd: {e}"))?;
    let mut poller = Poller::<8>::new().map_err(|e| format!("epoll: {e}"))?;
    let epoll = |e: std::io::Error| format!("epoll: {e}");
    poller.add(&timer, TOKEN_TIMER).map_err(epoll)?;
    poller.add(flow.listener(), TOKEN_FLOW).map_err(epoll)?;
    poller.add(gnss.listener(), TOKEN_GNSS).map_err(epoll)?;
    poller.add(mag.listener(), TOKEN_MAG).map_err(epoll)?;
    poller.add(odom.listener(), TOKEN_ODOM).map_err(epoll)?;

    let mut state_pub = crate::warm::StatePublisher::new(&ipc, &config, &start).map_err(e)?;
    eprintln!("fusion: {}", start.reason);
    let mut hops = [
        Hop::new("gnss"),
        Hop::new("flow"),
        Hop::new("mag"),
        Hop::new("odom"),
    ];
    let mut compute = LatencyHistogram::new("compute");
    let mut pose_meas_to_pub = LatencyHistogram::new("pose.meas_to_pub");
    let mut steps: u64 = 0;
    let mut timer_steps: u64 = 0;
    let mut skipped_triggers: u64 = 0;
    let mut overruns: u64 = 0;
    let mut publish_errors: u64 = 0;
    // Heap allocations in the loop body: agriloc's own work (drain, push, step) must make none;
    // iceoryx2 0.10 makes exactly one per loan (an `Rc` in ChunkMutSharedState::new,
    // eclipse-iceoryx/iceoryx2#101), counted apart so the two are never confused.
    let mut own_allocs: u64 = 0;
    let mut own_alloc_steps: u64 = 0;
    let mut ipc_allocs: u64 = 0;
    let mut connect_allocs: u64;
    // Pose times never go back, also across fusion generations: a predecessor's last pose is
    // older than this process, so no step lies before its start. (At 25 Hz reads a warm
    // start's first flow trigger — history, or a read whose window began before the start —
    // has a mid-window time that can lie before the predecessor's last timer pose; it is
    // fused, but steps nothing.)
    let mut last_step_ns: u64 = monotonic_ns();
    let mut last_flow_ns: u64 = 0;
    let mut triggers = [(0u64, 0u64); MAX_TRIGGERS];
    let stop_at = args
        .duration
        .filter(|d| *d > 0.0)
        .map(|d| monotonic_ns() + (d * 1e9) as u64);
    let mut last_message = String::new();
    health.set_message(&start.reason);
    health.publish_now(monotonic_ns());

    loop {
        // On stop, one last pass without waiting: what the producers sent before they stopped
        // is still fused and stepped (they are stopped first), then the final report goes out.
        let stopping = stop_requested() || stop_at.is_some_and(|s| monotonic_ns() >= s);
        let mut tick = false;
        let mut link_change = false;
        let mut on_link = |ev: LinkEvent| {
            if matches!(
                ev,
                LinkEvent::PublisherUp | LinkEvent::PublisherDown | LinkEvent::PublisherDead
            ) {
                link_change = true;
            }
        };
        // Collect the ready tokens first (the poller borrows its event buffer).
        let mut ready = [false; 5];
        for token in poller.wait(if stopping { 0 } else { 100 }) {
            if let Some(r) = ready.get_mut(token as usize) {
                *r = true;
            }
        }
        if ready[TOKEN_TIMER as usize] {
            let n = timer.consume();
            tick = n > 0;
            overruns += n.saturating_sub(1);
        }
        // Drain the listeners (else they stay readable), noting publisher comings and goings.
        flow.drain_events(&mut on_link);
        gnss.drain_events(&mut on_link);
        mag.drain_events(&mut on_link);
        odom.drain_events(&mut on_link);
        if link_change {
            // A producer went away or came back: connect to a new one immediately. A crashed
            // one's resources are freed by the supervisor (which reaps it) and by its successor's
            // node creation, not here: scanning every node of the machine in this loop stalled
            // the pose stream for tens of ms per producer restart.
            flow.update_connections();
            gnss.update_connections();
            mag.update_connections();
            odom.update_connections();
        }

        let allocs_before = allocations();
        shm_types::alloc::arm(true);
        let ipc_allocs_before = ipc_allocs;
        let receive_allocs_before: u64 = hops.iter().map(|h| h.receive_allocs).sum();
        let t_wake = monotonic_ns();
        // Drain everything; samples are read in place in shared memory.
        drain(&gnss, &mut hops[0], |s| {
            runner.push_gnss(s);
        });
        drain(&mag, &mut hops[2], |s| {
            runner.push_mag(s);
        });
        drain(&odom, &mut hops[3], |s| {
            runner.push_odom(s);
        });
        let mut n_flow = 0usize;
        drain(&flow, &mut hops[1], |s: &FlowSample| {
            let t_recv = monotonic_ns();
            // Only a sample the core took can time a step: a refused one (invalid, late, or
            // 1e18 ns ahead) once stepped fusion to its time, and every later input was late.
            // Nor can a measurement from after its own arrival, or one the predecessor
            // consumed (warm-start history).
            if runner.push_flow(s)
                && s.header.t_meas_ns > runner.consumed_before_ns()
                && s.header.t_meas_ns <= t_recv.saturating_add(MAX_TRIGGER_AHEAD_NS)
            {
                triggers[n_flow % MAX_TRIGGERS] = (s.header.t_meas_ns, t_recv);
                n_flow += 1;
            }
        });
        // More than 256 ms of flow in one wake (a warm start's catch-up, a stall): all fused,
        // poses only at the newest MAX_TRIGGERS (oldest first), the older ones skipped.
        let n_trig = n_flow.min(MAX_TRIGGERS);
        if n_flow > MAX_TRIGGERS {
            triggers.rotate_left(n_flow % MAX_TRIGGERS);
        }
        skipped_triggers += (n_flow - n_trig) as u64;

        let mut step_at = |t_k: u64, trigger: Trigger, runner: &mut FusionRunner| {
            let t0 = monotonic_ns();
            let pose: FusedPose = runner.step(t_k, trigger);
            compute.record_between(t0, monotonic_ns());
            let a = allocations();
            shm_types::alloc::arm(false);
            let sent = pose_pub.publish(&pose);
            shm_types::alloc::arm(true);
            ipc_allocs += allocations() - a;
            match sent {
                Ok(sent) => {
                    if let Trigger::Flow { t_meas_ns, .. } = trigger {
                        pose_meas_to_pub.record_between(t_meas_ns, sent.t_pub_ns);
                    }
                }
                Err(_) => publish_errors += 1,
            }
            steps += 1;
        };
        if n_trig > 0 {
            let mut stepped = false;
            for &(t_meas, t_recv) in &triggers[..n_trig] {
                // Steps are monotonic: a flow sample older than the last step (after a timer
                // tick) is still fused, but no pose is computed at its time.
                if t_meas <= last_step_ns {
                    skipped_triggers += 1;
                    continue;
                }
                step_at(
                    t_meas,
                    Trigger::Flow {
                        t_meas_ns: t_meas,
                        t_recv_ns: t_recv,
                    },
                    &mut runner,
                );
                last_step_ns = t_meas;
                stepped = true;
            }
            // Flow drives the steps: push the fallback timer back. A flow read slower than
            // the timer (25 Hz: its mid-window time is 20 ms old on arrival) steps nothing,
            // and the timer keeps its 4 ms grid.
            if stepped {
                last_flow_ns = t_wake;
                let _ = timer.arm_at(t_wake + FLOW_SILENCE_NS, TICK);
            }
        } else if tick && t_wake.saturating_sub(last_flow_ns) >= FLOW_SILENCE_NS {
            let t_k = t_wake.max(last_step_ns + 1);
            step_at(t_k, Trigger::Timer, &mut runner);
            last_step_ns = t_k;
            timer_steps += 1;
        }
        shm_types::alloc::arm(false);
        // The state for a successor's warm start, at 20 Hz (its loan allocates inside
        // iceoryx2, counted with the pose's).
        let a = allocations();
        if steps > 0 {
            let st = runner.warm_state();
            state_pub.maybe_publish(t_wake, st.as_ref(), runner.first_input_ns());
        }
        ipc_allocs += allocations() - a;
        let receive_allocs: u64 = hops.iter().map(|h| h.receive_allocs).sum();
        let allocs = (allocations() - allocs_before)
            .saturating_sub(ipc_allocs - ipc_allocs_before)
            .saturating_sub(receive_allocs - receive_allocs_before);
        connect_allocs = receive_allocs;
        if allocs > 0 {
            own_allocs += allocs;
            own_alloc_steps += 1;
        }

        let now = monotonic_ns();
        // Health is filled when due and once more on the way out (the final report).
        if health.is_due(now) || stopping {
            fill_health(
                &mut health,
                &runner,
                &hops,
                &compute,
                &pose_meas_to_pub,
                [
                    steps,
                    timer_steps,
                    skipped_triggers,
                    overruns,
                    publish_errors,
                    own_allocs,
                    own_alloc_steps,
                    ipc_allocs,
                    connect_allocs,
                    gnss.link_errors()
                        + flow.link_errors()
                        + mag.link_errors()
                        + odom.link_errors(),
                ],
                &mut last_message,
            );
            health.set_counter("warm_start", i64::from(warm_started));
            health.set_counter("generation", i64::from(start.generation));
            health.set_counter("warm_history_dropped", runner.already_consumed as i64);
            if steps == 0 && last_message.is_empty() {
                health.set_message(&start.reason);
            }
            if stopping {
                break;
            }
            health.publish_now(now);
        }
    }
    health.publish_final();
    Ok(())
}

fn drain<T: Message>(sub: &Subscriber<T>, hop: &mut Hop, mut f: impl FnMut(&T)) {
    loop {
        let a = allocations();
        shm_types::alloc::arm(false);
        let got = sub.receive();
        shm_types::alloc::arm(true);
        hop.receive_allocs += allocations() - a;
        let Ok(Some(s)) = got else { break };
        let t_recv = monotonic_ns();
        hop.record(&*s, t_recv);
        f(&s);
    }
}

fn fill_health(
    health: &mut HealthReporter,
    runner: &FusionRunner,
    hops: &[Hop; 4],
    compute: &LatencyHistogram,
    pose_meas_to_pub: &LatencyHistogram,
    c: [u64; 10],
    last_message: &mut String,
) {
    let [
        steps,
        timer_steps,
        skipped,
        overruns,
        publish_errors,
        own_allocs,
        own_alloc_steps,
        ipc_allocs,
        connect_allocs,
        link_errors,
    ] = c;
    health.set_counter("steps", steps as i64);
    health.set_counter("timer_steps", timer_steps as i64);
    health.set_counter("skipped_triggers", skipped as i64);
    health.set_counter("timer_overruns", overruns as i64);
    health.set_counter("publish_errors", publish_errors as i64);
    health.set_counter("loop_allocations", own_allocs as i64);
    health.set_counter("steps_that_allocated", own_alloc_steps as i64);
    health.set_counter("ipc_loan_allocations", ipc_allocs as i64);
    health.set_counter("ipc_receive_allocations", connect_allocs as i64);
    health.set_counter("gnss_without_position", runner.gnss_without_position as i64);
    health.set_counter("link_errors", link_errors as i64);
    let generations = runner.generations();
    for (i, name) in ["gnss", "flow", "mag", "odom"].iter().enumerate() {
        health.set_counter(&format!("{name}_received"), hops[i].received as i64);
        health.set_counter(&format!("{name}_refused"), runner.refused[i] as i64);
        // How many times the producer changed (a restart, a swap): its publisher generation.
        // (It took the slot of the publisher up/down event count, which nothing read: the
        // report has 64 slots.)
        health.set_counter(&format!("{name}_generation"), i64::from(generations[i]));
        health.set_latency(&hops[i].pub_to_recv);
        health.set_latency(&hops[i].meas_to_recv);
    }
    health.set_latency(compute);
    health.set_latency(pose_meas_to_pub);
    // Per aiding source (PX4's estimator status): filtered test ratio (normally below 0.5,
    // > 1 means rejected) in thousandths, and fused / rejected / unusable counts.
    let r = runner.aid_records();
    for (name, a) in [
        ("gnss_pos", &r.gnss_pos),
        ("gnss_vel", &r.gnss_vel),
        ("flow", &r.flow),
        ("gyro", &r.gyro),
        ("mag", &r.mag),
        ("wheel", &r.wheel),
    ] {
        let ratio = if a.test_ratio_filtered.is_finite() {
            (a.test_ratio_filtered * 1000.0) as i64
        } else {
            -1
        };
        health.set_counter(&format!("{name}_ratio_milli"), ratio);
        health.set_counter(&format!("{name}_fused"), a.fused as i64);
        health.set_counter(&format!("{name}_rejected"), a.rejected as i64);
        health.set_counter(&format!("{name}_unusable"), a.unusable as i64);
    }
    // Cross-source consistency (whether a source is isolated now is its `source_state` on the
    // pose): isolation and conflict episodes, frozen flow, adaptive noise factors (× 1000).
    let c = runner.consistency();
    for (i, name) in ["flow", "wheel", "gnss_vel"].iter().enumerate() {
        health.set_counter(&format!("{name}_isolations"), i64::from(c.isolations[i]));
    }
    health.set_counter("flow_frozen", i64::from(c.flow_frozen));
    health.set_counter("speed_conflicts", i64::from(c.conflicts));
    for (i, name) in ["flow", "wheel", "mag"].iter().enumerate() {
        health.set_counter(
            &format!("{name}_noise_factor_milli"),
            (c.noise_factor[i] * 1000.0) as i64,
        );
    }
    let (restarts, buffered) = runner.restarts_and_buffered();
    health.set_counter("filter_restarts", restarts as i64);
    health.set_counter("inputs_buffered", buffered as i64);
    let missing: Vec<&str> = ["gnss", "flow", "mag", "odom"]
        .iter()
        .enumerate()
        .filter(|(i, _)| hops[*i].received == 0)
        .map(|(_, n)| *n)
        .collect();
    // Why a source is not fused, loudest first: late inputs (with how late, and the remedy).
    let mut why: Vec<String> = Vec::new();
    for (i, sensor) in agriloc_fusion::Sensor::ALL.into_iter().enumerate() {
        let name = ["gnss", "flow", "mag", "odom"][i];
        // Only a late source takes counter slots (the report has 64).
        if let Some(l) = runner.lateness(sensor) {
            health.set_counter(&format!("{name}_late"), i64::from(l.count));
            // Rounded to the ms, as the message says them.
            let ms = |ns: i64| (ns + 500_000).div_euclid(1_000_000);
            health.set_counter(&format!("{name}_late_min_ms"), ms(l.min_ns));
            health.set_counter(&format!("{name}_late_max_ms"), ms(l.max_ns));
            why.push(l.explain(sensor, hops[i].received));
        }
    }
    if !missing.is_empty() {
        why.push(format!("no samples yet from: {}", missing.join(", ")));
    }
    let msg = why.join("; ");
    if msg != *last_message {
        health.set_message(&msg);
        *last_message = msg;
    }
    health.set_state(if steps > 0 {
        Health::STATE_RUNNING
    } else {
        Health::STATE_DEGRADED
    });
}
