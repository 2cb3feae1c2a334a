"""The daemon's events (smpc_offboard.contracts.events): one definition each, logged for people,
printed as EVENT lines and written to the flight log for programs. t is the wall clock."""

from __future__ import annotations

from smpc_offboard.contracts.events import kind

PHASE = kind("phase", "phase {old} -> {new}{why_text}")
READY = kind("ready", "ready: sysid {sysid} on {connection}, zenoh {zenoh}, log {log}, mode {mode}")
FOXGLOVE = kind("foxglove", "Foxglove live view on ws://{host}:{port}")
MESSAGE_INTERVAL = kind("message_interval", "SET_MESSAGE_INTERVAL {message_id} -> {result}", "warning")
PLACED = kind("placed", "vehicle placed: local origin at world ENU ({x:.2f}, {y:.2f}, {z:.2f}) m from {source}, "
                        "heights from {heights}")
PLACEMENT_DISAGREES = kind("placement_disagrees", "the vehicle's {source} places its origin {offset_m:.1f} m from "
                           "--local-origin {configured}: using {source}", "warning")
HOVER_THRUST = kind("hover_thrust", "MPC_THR_HOVER = {value:.4f}")
HOVER_THRUST_DEFAULT = kind("hover_thrust_default", "MPC_THR_HOVER not read; using hover_thrust_normalized {value}",
                            "warning")
PREFLIGHT_PASSED = kind("preflight_passed", "pre-arm checks passed (mode {mode}, {tracks} obstacle tracks)")
MODE_CONFIRMED = kind("mode_confirmed", "mode {mode} confirmed by HEARTBEAT (ACK {ack})")
MODE_NOT_ENTERED = kind("mode_not_entered", "mode {mode} not entered (attempt {attempt}, ACK {ack})", "warning")
ARMED = kind("armed", "armed, confirmed by HEARTBEAT (ACK {ack})")
ARMING_NOT_CONFIRMED = kind("arming_not_confirmed", "arming not confirmed (attempt {attempt}, ACK {ack})", "warning")
LANDED = kind("landed", "landed and disarmed")
GOAL = kind("goal", "goal reached after {flight_time_s:.2f} s")
FEED_SILENT = kind("feed_silent", "obstacle feed silent for {age_s:.1f} s: slowing the mission to a stop", "warning")
FEED_BACK = kind("feed_back", "obstacle feed back: mission speed restored")
TELEMETRY_STALE = kind("telemetry_stale", "vehicle telemetry stale ({age_s:.2f} s): level hover for {hover_s} s",
                       "warning")
STOPPED_COMMANDING = kind("stopped_commanding", "stopped commanding: {why}", "warning")
TELEMETRY_FRESH = kind("telemetry_fresh", "telemetry fresh again: resuming")
LEFT_OFFBOARD = kind("left_offboard", "the vehicle left OFFBOARD (now {mode}): stopped commanding", "warning")
STATUS = kind("status", "status {phase} pos=({x:.1f}, {y:.1f}, {z:.1f}) speed={speed_m_s:.1f} "
              "nearest_clearance={clearance_m:.2f} step_ms={step_ms:.2f} solve_ms={solve_ms:.3f} {solver_status}",
              "debug")
OVERRUN = kind("overrun", "tick overrun #{count}: {tick_ms:.1f} ms, started {late_ms:.1f} ms late (period "
               "{period_ms:.1f} ms, step {step_ms:.2f} ms) in phase {phase}", "warning")
SOLVER_FAILING = kind("solver_failing", "the QP failed {failures} ticks in a row ({status}): {fallback} setpoint sent",
                      "warning")
SOLVER_BACK = kind("solver_back", "the QP solves again after {failures} failed ticks")
NO_PROGRESS = kind("no_progress", "no progress along the mission for {seconds:.0f} s (at {progress_s:.1f} of "
                   "{duration_s:.1f} s): holding", "error")
RISK_BUDGET_SPENT = kind("risk_budget_spent", "the flight's risk budget is spent: {spent:.4f} expected collision "
                         "steps against risk_per_flight {budget} (the obstacles leave less room than the budget "
                         "needs); flying on at the least risk that still gets through", "warning")
LOOP_SCHED = kind("loop_sched", "control loop thread: {detail}")
TICK_FAILED = kind("tick_failed", "tick failed: {error}", "error")
LOOP_STATS = kind("loop_stats", "loop over the last {window_s:.0f} s: {ticks} ticks, tick p50/p99/max "
                  "{tick_ms_p50:.2f}/{tick_ms_p99:.2f}/{tick_ms_max:.2f} ms, {overruns} overruns, RSS {rss_mb:.1f} MB",
                  "debug")
SIGNAL = kind("signal", "signal {name}: stopping")
ENDED = kind("ended", "flight ended (exit {code}): {reason}")
SUMMARY = kind("summary", "summary: {ticks} ticks, {setpoints_sent} setpoints, goal reached {goal_reached}, "
               "step p50/p99 {step_ms_p50}/{step_ms_p99} ms, tick p50/p99 {tick_ms_p50}/{tick_ms_p99} ms")
GUIDE_DETOUR = kind("guide_detour", "guide: round the obstacles ahead{moved_text}")
GUIDE_BLOCKED = kind("guide_blocked", "guide: {why}: waiting (Hold in {hold_s:.0f} s unless it clears)", "warning")
GUIDE_CLEAR = kind("guide_clear", "guide: the way is clear again after {waited_s:.1f} s")
NEIGHBOUR_HEARD = kind("neighbour_heard", "vehicle {vehicle} heard: its plans are taken ({phase}, radius "
                       "{radius_m} m, priority {priority})")
NEIGHBOUR_LOST = kind("neighbour_lost", "vehicle {vehicle}: no plan for {timeout_s} s, dropped (detections or tracks "
                      "of it still count)", "warning")
NEIGHBOUR_CLOCK = kind("neighbour_clock", "vehicle {vehicle}: {why} (least receive-minus-stamp {min_delay_s} s, "
                       "fleet.neighbours.clock_offset_bound_s {bound_s} s)", "warning")
