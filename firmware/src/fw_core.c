/* fw_core.c -- the firmware's obligations (docs/protocol.md sections 5, 6 and 8b), transport-neutral.
 *
 * Every tick (tau = 0.2 s) a SensorFrame; every valid WheelCommand applied at once; the 0.5 s
 * wheel watchdog; a Heartbeat every second; the instance watch that reports two runtimes
 * speaking for this robot; the bring-up test commands.  The transports (fw_mavlink.c,
 * fw_can.c) encode what this file decides to send and hand it what they decoded and verified.
 */
#include <math.h>
#include <string.h>

#include "fw_internal.h"

static const swarm_fw_transport_t *transport_of(const swarm_fw_t *fw)
{
    (void)fw; /* a build with one transport has no choice to make */
#ifndef SWARM_FW_NO_CAN
    if (fw->cfg.transport != SWARM_TRANSPORT_MAVLINK) {
        return &swarm_fw_can_transport;
    }
#endif
#ifndef SWARM_FW_NO_MAVLINK
    return &swarm_fw_mavlink_transport;
#else
    return &swarm_fw_can_transport;
#endif
}

swarm_fw_config_t swarm_fw_default_config(uint8_t robot_id, swarm_transport_t transport)
{
    swarm_fw_config_t cfg;
    memset(&cfg, 0, sizeof cfg);
    cfg.robot_id = robot_id;
    cfg.transport = transport;
    return cfg;
}

int swarm_fw_init(swarm_fw_t *fw, const swarm_fw_config_t *cfg)
{
    if (cfg->robot_id < 1 || cfg->robot_id > SWARM_MAX_ROBOT_ID) {
        return -1;
    }
    switch (cfg->transport) {
#ifndef SWARM_FW_NO_MAVLINK
    case SWARM_TRANSPORT_MAVLINK:
        break;
#endif
#ifndef SWARM_FW_NO_CAN
    case SWARM_TRANSPORT_CAN:
    case SWARM_TRANSPORT_CAN_FD:
        break;
#endif
    default:
        return -1;
    }
    memset(fw, 0, sizeof *fw);
    fw->cfg = *cfg;
    fw->status = SWARM_STATUS_OK;
    fw->action = -1;
    fw->now_ms = swarm_hal_millis(cfg->hal);
    fw->next_frame_ms = fw->now_ms;     /* the first frame and heartbeat at the first poll */
    fw->next_heartbeat_ms = fw->now_ms;
    fw->sign_last_timestamp = cfg->signing_timestamp_floor;
    swarm_hal_set_wheels(cfg->hal, 0.0f, 0.0f); /* a robot that boots stands still */
    transport_of(fw)->start(fw);
    return 0;
}

/* ---- the wheels ------------------------------------------------------------------------------ */
static void drive(swarm_fw_t *fw, float linear_mps, float angular_radps)
{
    /* left = v - w * axle / 2, right = v + w * axle / 2 (docs/protocol.md section 3) */
    float half_axle = SWARM_AXLE_LENGTH_M / 2.0f;
    swarm_hal_set_wheels(fw->cfg.hal, linear_mps - angular_radps * half_axle, linear_mps + angular_radps * half_axle);
    fw->wheels_moving = linear_mps != 0.0f || angular_radps != 0.0f;
}

void swarm_fw_take_command(swarm_fw_t *fw, float linear_mps, float angular_radps, int8_t action, uint32_t seq)
{
    if (fw->status == SWARM_STATUS_SHUTDOWN) {
        fw->counters.ignored++; /* shut down: the wheels stay stopped */
        return;
    }
    fw->now_ms = swarm_hal_millis(fw->cfg.hal);
    fw->have_command = true;
    fw->last_command_ms = fw->now_ms;
    fw->linear_mps = linear_mps;
    fw->angular_radps = angular_radps;
    fw->action = action;
    fw->command_seq = seq;
    fw->status = SWARM_STATUS_OK;
    fw->counters.commands++;
    drive(fw, linear_mps, angular_radps);
}

static void watchdog(swarm_fw_t *fw)
{
    /* the last line of defence: whatever the link says, 0.5 s without a valid command stops the wheels */
    if (!fw->have_command || fw->status != SWARM_STATUS_OK) {
        return;
    }
    if (swarm_fw_reached(fw->now_ms, fw->last_command_ms + SWARM_FIRMWARE_TIMEOUT_MS)) {
        swarm_hal_set_wheels(fw->cfg.hal, 0.0f, 0.0f);
        fw->wheels_moving = false;
        fw->status = SWARM_STATUS_STOPPED_BY_TIMEOUT;
        fw->counters.watchdog_stops++;
    }
}

bool swarm_fw_current_command(const swarm_fw_t *fw, float *linear_mps, float *angular_radps, int8_t *action,
                              uint32_t *seq)
{
    if (!fw->have_command || fw->status != SWARM_STATUS_OK) {
        return false;
    }
    *linear_mps = fw->linear_mps;
    *angular_radps = fw->angular_radps;
    *action = fw->action;
    *seq = fw->command_seq;
    return true;
}

/* ---- frames and heartbeats ------------------------------------------------------------------- */
static uint16_t reading_count(float d)
{
    /* the contract's grid: round(d / 1 cm), half to even (rint in the default rounding mode), as
     * numpy.round does in runtime.contract.quantise_distances; nothing seen: inf, NaN, too far */
    double q;
    if (!(d >= 0.0f)) {
        return d < 0.0f ? 0u : SWARM_CAN_NOTHING_SEEN; /* a negative distance is touching; NaN sees nothing */
    }
    if (isinf(d)) {
        return SWARM_CAN_NOTHING_SEEN;
    }
    q = rint((double)d / SWARM_READING_QUANTUM_M);
    return q >= (double)SWARM_CAN_NOTHING_SEEN ? SWARM_CAN_NOTHING_SEEN : (uint16_t)q;
}

static void send_frame(swarm_fw_t *fw)
{
    swarm_fw_frame_t frame;
    float distances[SWARM_N_SENSORS];
    swarm_pose_t pose;
    unsigned k;
    frame.seq = fw->frame_seq++;
    if (fw->paused) {
        fw->counters.frames_paused++; /* the tick passes; its frame is not sent */
        return;
    }
    swarm_hal_read_distances(fw->cfg.hal, distances);
    for (k = 0; k < SWARM_N_SENSORS; k++) {
        frame.counts[k] = reading_count(distances[k]);
    }
    memset(&pose, 0, sizeof pose);
    frame.pose_valid = swarm_hal_read_pose(fw->cfg.hal, &pose);
    if (frame.pose_valid && !(swarm_fw_finite_within(pose.x_m, SWARM_MAX_POSITION_M) &&
                              swarm_fw_finite_within(pose.y_m, SWARM_MAX_POSITION_M) &&
                              swarm_fw_finite_within(pose.yaw_rad, SWARM_MAX_YAW_RAD))) {
        frame.pose_valid = false; /* a pose no record can carry is no pose */
    }
    frame.time_ms = frame.pose_valid ? pose.time_ms : fw->now_ms;
    frame.x_m = frame.pose_valid ? pose.x_m : 0.0f;
    frame.y_m = frame.pose_valid ? pose.y_m : 0.0f;
    frame.yaw_rad = frame.pose_valid ? pose.yaw_rad : 0.0f;
    frame.status = fw->status;
    transport_of(fw)->send_frame(fw, &frame);
    fw->counters.frames_sent++;
}

static void send_heartbeat(swarm_fw_t *fw)
{
    swarm_fw_heartbeat_t hb;
    hb.seq = fw->heartbeat_seq++;
    hb.role = SWARM_ROLE_FIRMWARE;
    hb.status = fw->status;
    hb.instance = SWARM_NO_INSTANCE; /* firmware heartbeats carry none (docs/protocol.md section 8b) */
    transport_of(fw)->send_heartbeat(fw, &hb);
    fw->counters.heartbeats_sent++;
}

/* the next due time of a periodic event: one period on, or one period from now if we fell behind */
static uint32_t next_due(uint32_t due, uint32_t period, uint32_t now)
{
    due += period;
    return swarm_fw_reached(now, due) ? now + period : due;
}

void swarm_fw_poll(swarm_fw_t *fw)
{
    fw->now_ms = swarm_hal_millis(fw->cfg.hal);
    if (fw->reboot_requested) {
        swarm_hal_reboot(fw->cfg.hal); /* after the receive that asked for it has been handled */
        return;
    }
    watchdog(fw);
    if (fw->paused && swarm_fw_reached(fw->now_ms, fw->paused_until_ms)) {
        fw->paused = false;
    }
    if (swarm_fw_reached(fw->now_ms, fw->next_heartbeat_ms)) {
        send_heartbeat(fw);
        fw->next_heartbeat_ms = next_due(fw->next_heartbeat_ms, SWARM_HEARTBEAT_PERIOD_MS, fw->now_ms);
    }
    if (!fw->cfg.frames_on_demand && swarm_fw_reached(fw->now_ms, fw->next_frame_ms)) {
        send_frame(fw);
        fw->next_frame_ms = next_due(fw->next_frame_ms, SWARM_TAU_MS, fw->now_ms);
    }
}

void swarm_fw_sample_ready(swarm_fw_t *fw)
{
    fw->now_ms = swarm_hal_millis(fw->cfg.hal);
    watchdog(fw); /* the frame reports the status as of now */
    send_frame(fw);
}

/* ---- instances (docs/protocol.md section 8b; runtime/identity.py InstanceWatch) ----------------- */
static bool known_duplicate(const swarm_fw_t *fw, uint32_t instance)
{
    unsigned k;
    for (k = 0; k < SWARM_FW_INSTANCES; k++) {
        if (fw->duplicate_ids[k] == instance && instance != SWARM_NO_INSTANCE) {
            return true;
        }
    }
    return false;
}

static void note_duplicate(swarm_fw_t *fw, uint32_t instance)
{
    if (!known_duplicate(fw, instance)) {
        fw->duplicate_ids[fw->duplicate_next] = instance;
        fw->duplicate_next = (uint8_t)((fw->duplicate_next + 1) % SWARM_FW_INSTANCES);
    }
}

bool swarm_fw_take_runtime_heartbeat(swarm_fw_t *fw, uint32_t seq, uint8_t status, uint32_t instance,
                                     swarm_fw_heartbeat_t *answer)
{
    /* An instance heard, then superseded by another, that speaks again while the other is alive
     * (heard within 3 s) is a duplicate; a restarted runtime is not (its old instance fell silent). */
    uint32_t now = swarm_hal_millis(fw->cfg.hal);
    swarm_fw_instance_t *me = NULL, *rival = NULL, *slot = NULL;
    bool any_rival = false, known = false, duplicate = false;
    unsigned k;
    if (instance == SWARM_NO_INSTANCE) {
        return false;
    }
    for (k = 0; k < SWARM_FW_INSTANCES; k++) {
        swarm_fw_instance_t *e = &fw->instances[k];
        if (e->used && now - e->last_heard_ms > SWARM_DUPLICATE_WINDOW_MS) {
            e->used = false; /* not heard for three heartbeats: no longer alive */
        }
        if (!e->used) {
            if (slot == NULL) {
                slot = e;
            }
            continue;
        }
        if (e->instance == instance) {
            me = e;
        } else {
            any_rival = true;
            known = known || known_duplicate(fw, e->instance);
            if (rival == NULL || (int32_t)(e->last_heard_ms - rival->last_heard_ms) > 0) {
                rival = e; /* the rival heard last */
            }
        }
    }
    known = known || known_duplicate(fw, instance);
    if (any_rival && ((me != NULL && instance != fw->current_instance) || known)) {
        duplicate = true;
        fw->counters.duplicate_heartbeats++;
        note_duplicate(fw, instance);
        note_duplicate(fw, rival->instance);
        answer->seq = rival->seq;
        answer->role = SWARM_ROLE_RUNTIME;
        answer->status = rival->status;
        answer->instance = rival->instance;
    }
    if (me == NULL) {
        if (slot == NULL) { /* full: the instance heard longest ago makes room */
            slot = &fw->instances[0];
            for (k = 1; k < SWARM_FW_INSTANCES; k++) {
                if ((int32_t)(fw->instances[k].last_heard_ms - slot->last_heard_ms) < 0) {
                    slot = &fw->instances[k];
                }
            }
        }
        me = slot;
        me->used = true;
        me->instance = instance;
    }
    me->last_heard_ms = now;
    me->seq = seq;
    me->status = status;
    fw->current_instance = instance;
    return duplicate;
}

/* ---- bring-up test commands ------------------------------------------------------------------ */
/* the longest pause a test command may ask for: a forgotten pause must end by itself */
#define MAX_PAUSE_MS 60000.0f

bool swarm_fw_take_test_command(swarm_fw_t *fw, uint32_t command, float param1)
{
    if (!fw->cfg.test_commands) {
        return false;
    }
    if (command == SWARM_TEST_CMD_PAUSE_FRAMES) {
        float ms = param1 > MAX_PAUSE_MS ? MAX_PAUSE_MS : param1;
        if (!(ms > 0.0f)) {
            fw->paused = false; /* 0 (or NaN): resume now */
        } else {
            fw->paused = true;
            fw->paused_until_ms = swarm_hal_millis(fw->cfg.hal) + (uint32_t)ms;
        }
    } else if (command == SWARM_TEST_CMD_REBOOT && param1 == 1.0f) {
        fw->reboot_requested = true;
    } else {
        return false;
    }
    fw->counters.test_commands++;
    return true;
}

void swarm_fw_shutdown(swarm_fw_t *fw)
{
    /* the runtime stops and exits on the first SHUTDOWN heartbeat it hears: a lost one must not leave it running */
    unsigned k;
    swarm_hal_set_wheels(fw->cfg.hal, 0.0f, 0.0f);
    fw->wheels_moving = false;
    fw->status = SWARM_STATUS_SHUTDOWN;
    for (k = 0; k < SWARM_SHUTDOWN_REPEATS; k++) {
        send_heartbeat(fw);
    }
}

uint32_t swarm_fw_next_deadline_ms(const swarm_fw_t *fw)
{
    uint32_t due = fw->next_heartbeat_ms;
    if (fw->reboot_requested) {
        return fw->now_ms;
    }
    if (!fw->cfg.frames_on_demand && (int32_t)(fw->next_frame_ms - due) < 0) {
        due = fw->next_frame_ms;
    }
    if (fw->have_command && fw->status == SWARM_STATUS_OK &&
        (int32_t)(fw->last_command_ms + SWARM_FIRMWARE_TIMEOUT_MS - due) < 0) {
        due = fw->last_command_ms + SWARM_FIRMWARE_TIMEOUT_MS;
    }
    if (fw->paused && (int32_t)(fw->paused_until_ms - due) < 0) {
        due = fw->paused_until_ms;
    }
    return due;
}

void swarm_fw_count_malformed(swarm_fw_t *fw) { fw->counters.malformed++; }

/* ---- small shared helpers and accessors -------------------------------------------------------- */
bool swarm_fw_finite_within(double value, double limit) { return isfinite(value) && fabs(value) <= limit; }

const swarm_fw_counters_t *swarm_fw_counters(const swarm_fw_t *fw) { return &fw->counters; }
uint8_t swarm_fw_status(const swarm_fw_t *fw) { return fw->status; }
uint32_t swarm_fw_frame_seq(const swarm_fw_t *fw) { return fw->frame_seq; }
bool swarm_fw_reboot_requested(const swarm_fw_t *fw) { return fw->reboot_requested; }
uint64_t swarm_fw_signing_timestamp(const swarm_fw_t *fw) { return fw->sign_last_timestamp; }
bool swarm_fw_last_receive_from_runtime(const swarm_fw_t *fw) { return fw->rx_from_peer; }
bool swarm_fw_runtime_heard(const swarm_fw_t *fw) { return fw->runtime_heard; }
