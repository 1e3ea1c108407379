/* fw_mavlink.c -- the MAVLink 2 transport of the reference firmware (docs/protocol_mavlink.md).
 *
 * The message structs, packers, CRC_EXTRA table and X.25 CRC are the MAVLink C library that
 * pymavlink's mavgen generates from runtime/links/dialect/swarm.xml at build time (never written
 * by hand).  What the library's own parser does not do the way this protocol needs is here, a
 * port of the Python reference (runtime/links/mavlink_framer.py, mavlink_codec.py,
 * mavlink_signing.py):
 *
 *   - datagram framing with the parse limits (1472 bytes, 16 frames, 8 false starts), one
 *     malformed count per run of junk, MAVLink 1 frames refused rather than parsed;
 *   - signing checked on the raw bytes before any field is read, and a stream's replay floor
 *     moved only after the signature verified (mavlink_parse_char's check is not used);
 *   - the record rules of a firmware: commands for another robot or component refused, a
 *     command whose fields no WheelCommand can hold malformed, everything else ignored.
 *
 * Signing is the MAVLink 2 standard's: the signature is the first 48 bits of
 * SHA-256(key | header | payload | CRC | link id | timestamp) -- a plain hash over the secret
 * and the frame, not an HMAC.
 */
#include <math.h>
#include <string.h>

#include "fw_internal.h"
#include "sha256.h"

/* the library's own signing code is not used (see above); one channel's status is enough */
#define MAVLINK_COMM_NUM_BUFFERS 1
#define MAVLINK_NO_SIGN_PACKET
#define MAVLINK_NO_SIGNATURE_CHECK
#include "swarm/mavlink.h"

#ifndef SWARM_FW_NO_MAVLINK

/* ---- framing constants of MAVLink 2 (the specification's; the Python framer's) ---- */
#define MAGIC_V2 0xFDu
#define MAGIC_V1 0xFEu
#define HEADER_V2 10u
#define HEADER_V1 6u
#define CRC_LEN 2u
#define SIGNATURE_LEN 13u
#define IFLAG_SIGNED 0x01u
#define MAX_FRAME_BYTES (HEADER_V2 + 255u + CRC_LEN + SIGNATURE_LEN)
#define HEARTBEAT_STANDARD_BYTES 9u /* HEARTBEAT's payload; the instance rides in the 4 bytes after */
#define TIMESTAMP_LIMIT (((uint64_t)1) << 48)

typedef struct {
    uint8_t bytes[SWARM_MAVLINK_MAX_DATAGRAM_BYTES];
    size_t n;
} datagram_t;

/* ---- signing ----------------------------------------------------------------------------------- */
static uint64_t signing_now(const swarm_fw_t *fw)
{
    /* 10 us units since 2015-01-01 UTC; 0 while the robot does not know the time */
    uint64_t unix_ms = swarm_hal_unix_ms(fw->cfg.hal);
    uint64_t epoch_ms = (uint64_t)SWARM_MAVLINK_EPOCH_UNIX_S * 1000u;
    return unix_ms > epoch_ms ? (unix_ms - epoch_ms) * (SWARM_SIGNING_UNITS_PER_S / 1000u) : 0u;
}

static uint64_t next_timestamp(swarm_fw_t *fw)
{
    /* strictly increasing even if the clock steps back or two frames share a 10 us tick */
    uint64_t ts = signing_now(fw);
    if (ts <= fw->sign_last_timestamp) {
        ts = fw->sign_last_timestamp + 1u;
    }
    if (ts >= TIMESTAMP_LIMIT) {
        ts = TIMESTAMP_LIMIT - 1u; /* centuries away; refused by receivers rather than wrapped */
    }
    fw->sign_last_timestamp = ts;
    return ts;
}

static void signature(const swarm_fw_t *fw, const uint8_t *frame, size_t n, uint8_t out[6])
{
    uint8_t digest[SWARM_SHA256_BYTES];
    swarm_sha256_t ctx;
    swarm_sha256_init(&ctx);
    swarm_sha256_update(&ctx, fw->cfg.swarm_key, 32);
    swarm_sha256_update(&ctx, frame, n);
    swarm_sha256_final(&ctx, digest);
    memcpy(out, digest, 6);
}

static swarm_fw_replay_t *replay_stream(swarm_fw_t *fw, uint8_t sysid, uint8_t compid, uint8_t link_id, bool make)
{
    swarm_fw_replay_t *free_slot = NULL, *oldest = NULL;
    unsigned k;
    for (k = 0; k < SWARM_FW_REPLAY_STREAMS; k++) {
        swarm_fw_replay_t *e = &fw->replay[k];
        if (!e->used) {
            if (free_slot == NULL) {
                free_slot = e;
            }
            continue;
        }
        if (e->sysid == sysid && e->compid == compid && e->link_id == link_id) {
            return e;
        }
        if (oldest == NULL || (int32_t)(e->touched - oldest->touched) < 0) {
            oldest = e;
        }
    }
    if (!make) {
        return NULL;
    }
    /* full: the stream updated longest ago is forgotten (a replay of it must still be fresh:
     * a new stream older than 60 s is refused) */
    free_slot = free_slot != NULL ? free_slot : oldest;
    memset(free_slot, 0, sizeof *free_slot);
    free_slot->used = true;
    free_slot->sysid = sysid;
    free_slot->compid = compid;
    free_slot->link_id = link_id;
    return free_slot;
}

/* docs/protocol_mavlink.md section 7, "Incoming, with a key set", steps 1-6; true: accept */
static bool verify(swarm_fw_t *fw, const uint8_t *f, size_t n, uint8_t sysid, uint8_t compid)
{
    uint8_t expected[6];
    uint8_t link_id;
    uint64_t ts, now, future, max_age;
    swarm_fw_replay_t *stream;
    if (n < HEADER_V2 + CRC_LEN + SIGNATURE_LEN || !(f[2] & IFLAG_SIGNED)) {
        return false; /* unsigned: signing is required */
    }
    signature(fw, f, n - 6, expected);
    if (!swarm_equal_ct(expected, f + n - 6, 6)) {
        return false; /* forged, or signed with another key */
    }
    link_id = f[n - SIGNATURE_LEN];
    ts = swarm_fw_get_u48(f + n - 12);
    if (fw->signed_any && sysid == fw->cfg.robot_id && compid == SWARM_COMPONENT_FIRMWARE) {
        /* our own stream: heard back on our link it is an echo; any other link id is a replay */
        return link_id == fw->cfg.signing_link_id;
    }
    now = signing_now(fw);
    future = (uint64_t)SWARM_SIGNING_MAX_FUTURE_S * SWARM_SIGNING_UNITS_PER_S;
    max_age = (uint64_t)SWARM_SIGNING_MAX_NEW_STREAM_AGE_S * SWARM_SIGNING_UNITS_PER_S;
    if (ts > now + future) {
        return false; /* too far ahead: would lock the stream out */
    }
    stream = replay_stream(fw, sysid, compid, link_id, false);
    if (stream != NULL) {
        if (ts <= stream->timestamp) {
            return false; /* replayed or reordered */
        }
    } else if (ts + max_age < now) {
        return false; /* the first frame of a stream, recorded long ago */
    }
    stream = replay_stream(fw, sysid, compid, link_id, true); /* only now does the floor move */
    stream->timestamp = ts;
    stream->touched = ++fw->replay_clock;
    return true;
}

/* ---- sending ----------------------------------------------------------------------------------- */
/* Append one frame of `msg` (payload `len` bytes, trailing zeros already trimmed) to the datagram. */
static void append(swarm_fw_t *fw, datagram_t *dg, const mavlink_message_t *msg, uint8_t len, uint8_t crc_extra)
{
    uint8_t *out = dg->bytes + dg->n;
    uint16_t crc;
    size_t n;
    bool sign = fw->cfg.swarm_key != NULL;
    out[0] = MAGIC_V2;
    out[1] = len;
    out[2] = sign ? IFLAG_SIGNED : 0u;
    out[3] = 0u;
    out[4] = fw->tx_seq++;
    out[5] = fw->cfg.robot_id;
    out[6] = SWARM_COMPONENT_FIRMWARE;
    out[7] = (uint8_t)msg->msgid;
    out[8] = (uint8_t)(msg->msgid >> 8);
    out[9] = (uint8_t)(msg->msgid >> 16);
    memcpy(out + HEADER_V2, _MAV_PAYLOAD(msg), len);
    crc = crc_calculate(out + 1, HEADER_V2 - 1u);
    crc_accumulate_buffer(&crc, (const char *)out + HEADER_V2, len);
    crc_accumulate(crc_extra, &crc);
    n = HEADER_V2 + len;
    swarm_fw_put_u16(out + n, crc);
    n += CRC_LEN;
    if (sign) {
        uint64_t ts = next_timestamp(fw);
        unsigned k;
        out[n] = fw->cfg.signing_link_id;
        for (k = 0; k < 6; k++) {
            out[n + 1 + k] = (uint8_t)(ts >> (8 * k)); /* 48-bit timestamp, little-endian */
        }
        signature(fw, out, n + 7, out + n + 7);
        n += SIGNATURE_LEN;
        fw->signed_any = true;
    }
    dg->n += n;
}

static uint8_t trimmed(const uint8_t *payload, uint8_t len)
{
    /* MAVLink 2 drops trailing zero bytes of a payload, keeping at least one */
    while (len > 1 && payload[len - 1] == 0) {
        len--;
    }
    return len;
}

static void flush(swarm_fw_t *fw, const datagram_t *dg)
{
    if (!swarm_hal_send(fw->cfg.hal, dg->bytes, dg->n)) {
        fw->counters.send_errors++;
    }
}

/* ---- headings (runtime/links/mavlink_velocity.py HeadingMemory) ------------------------------- */
static void note_heading(swarm_fw_t *fw, uint32_t seq, float yaw)
{
    unsigned k;
    for (k = 0; k < fw->heading_n; k++) { /* a seq noted again replaces its old entry */
        unsigned at = ((unsigned)fw->heading_next + SWARM_HEADINGS_KEPT - fw->heading_n + k) % SWARM_HEADINGS_KEPT;
        if (fw->heading_seq[at] == seq) {
            fw->heading_yaw[at] = yaw;
            return;
        }
    }
    fw->heading_seq[fw->heading_next] = seq;
    fw->heading_yaw[fw->heading_next] = yaw;
    fw->heading_next = (uint8_t)((fw->heading_next + 1) % SWARM_HEADINGS_KEPT);
    if (fw->heading_n < SWARM_HEADINGS_KEPT) {
        fw->heading_n++;
    }
}

/* the yaw of the frame with `seq`, else of the latest frame; false when no frame had a pose */
static bool heading_of(const swarm_fw_t *fw, uint32_t seq, float *yaw)
{
    unsigned k;
    if (fw->heading_n == 0) {
        return false;
    }
    for (k = 0; k < fw->heading_n; k++) {
        unsigned at = (fw->heading_next + SWARM_HEADINGS_KEPT - 1u - k) % SWARM_HEADINGS_KEPT;
        if (fw->heading_seq[at] == seq) {
            *yaw = fw->heading_yaw[at];
            return true;
        }
    }
    *yaw = fw->heading_yaw[(fw->heading_next + SWARM_HEADINGS_KEPT - 1u) % SWARM_HEADINGS_KEPT];
    return true;
}

static void mav_send_frame(swarm_fw_t *fw, const swarm_fw_frame_t *frame)
{
    /* 8 x DISTANCE_SENSOR, LOCAL_POSITION_NED, ATTITUDE, then SWARM_SENSOR_FRAME, one datagram, one time */
    static const float quaternions[SWARM_N_SENSORS][4] = SWARM_SENSOR_QUATERNIONS;
    datagram_t dg;
    mavlink_message_t msg;
    uint16_t parts = 0;
    unsigned k;
    dg.n = 0;
    for (k = 0; k < SWARM_N_SENSORS; k++) {
        uint16_t cm = frame->counts[k] > SWARM_RANGE_MAX_CM ? (uint16_t)(SWARM_RANGE_MAX_CM + 1) : frame->counts[k];
        mavlink_msg_distance_sensor_pack_chan(fw->cfg.robot_id, SWARM_COMPONENT_FIRMWARE, MAVLINK_COMM_0, &msg,
                                              frame->time_ms, SWARM_RANGE_MIN_CM, SWARM_RANGE_MAX_CM, cm,
                                              MAV_DISTANCE_SENSOR_INFRARED, (uint8_t)k, MAV_SENSOR_ROTATION_CUSTOM,
                                              255 /* covariance unknown */, 0.0f, 0.0f, quaternions[k], 0);
        append(fw, &dg, &msg, msg.len, MAVLINK_MSG_ID_DISTANCE_SENSOR_CRC);
        parts |= (uint16_t)(1u << k);
    }
    {
        /* world (x forward, y left, yaw ccw) -> NED: north = x, east = -y, yaw clockwise.  Sent
         * without a pose too (zeros, flag clear), as the reference does: the marker says which */
        mavlink_msg_local_position_ned_pack_chan(fw->cfg.robot_id, SWARM_COMPONENT_FIRMWARE, MAVLINK_COMM_0, &msg,
                                                 frame->time_ms, frame->x_m, -frame->y_m, 0.0f, 0.0f, 0.0f, 0.0f);
        append(fw, &dg, &msg, msg.len, MAVLINK_MSG_ID_LOCAL_POSITION_NED_CRC);
        mavlink_msg_attitude_pack_chan(fw->cfg.robot_id, SWARM_COMPONENT_FIRMWARE, MAVLINK_COMM_0, &msg,
                                       frame->time_ms, 0.0f, 0.0f, -frame->yaw_rad, 0.0f, 0.0f, 0.0f);
        append(fw, &dg, &msg, msg.len, MAVLINK_MSG_ID_ATTITUDE_CRC);
        parts |= SWARM_SENSOR_PART_POSITION | SWARM_SENSOR_PART_ATTITUDE;
    }
    if (frame->pose_valid) {
        note_heading(fw, frame->seq, frame->yaw_rad);
    }
    mavlink_msg_swarm_sensor_frame_pack_chan(fw->cfg.robot_id, SWARM_COMPONENT_FIRMWARE, MAVLINK_COMM_0, &msg,
                                             frame->time_ms, frame->seq, parts, frame->status,
                                             frame->pose_valid ? SWARM_SENSOR_FLAG_POSE_VALID : 0);
    append(fw, &dg, &msg, msg.len, MAVLINK_MSG_ID_SWARM_SENSOR_FRAME_CRC);
    flush(fw, &dg);
}

static uint8_t heartbeat_type(uint8_t role)
{
    return role == SWARM_ROLE_FIRMWARE  ? SWARM_HEARTBEAT_TYPE_FIRMWARE
           : role == SWARM_ROLE_RUNTIME ? SWARM_HEARTBEAT_TYPE_RUNTIME
                                        : SWARM_HEARTBEAT_TYPE_BRIDGE;
}

static uint8_t mav_state(uint8_t status)
{
    switch (status) {
    case SWARM_STATUS_STOPPED_BY_TIMEOUT: return SWARM_MAV_STATE_OF_STOPPED_BY_TIMEOUT;
    case SWARM_STATUS_FAULT: return SWARM_MAV_STATE_OF_FAULT;
    case SWARM_STATUS_BOOTING: return SWARM_MAV_STATE_OF_BOOTING;
    case SWARM_STATUS_SHUTDOWN: return SWARM_MAV_STATE_OF_SHUTDOWN;
    default: return SWARM_MAV_STATE_OF_OK;
    }
}

static void mav_send_heartbeat(swarm_fw_t *fw, const swarm_fw_heartbeat_t *hb)
{
    /* protocol_mavlink.md 5.1.  The firmware's: a rover vehicle in one fixed mode (GUIDED), armed
     * while its status is OK, its seq after the instance.  A runtime's (the answer to a duplicate):
     * custom_mode = seq, the instance after the standard nine bytes. */
    datagram_t dg;
    mavlink_message_t msg;
    uint8_t *payload;
    uint8_t len;
    bool firmware = hb->role == SWARM_ROLE_FIRMWARE;
    dg.n = 0;
    if (firmware) {
        uint8_t armed = hb->status == SWARM_STATUS_OK ? SWARM_FIRMWARE_ARMED_FLAG : 0u;
        mavlink_msg_heartbeat_pack_chan(fw->cfg.robot_id, SWARM_COMPONENT_FIRMWARE, MAVLINK_COMM_0, &msg,
                                        SWARM_HEARTBEAT_TYPE_FIRMWARE, SWARM_FIRMWARE_AUTOPILOT,
                                        (uint8_t)(SWARM_FIRMWARE_BASE_MODE | armed), SWARM_FIRMWARE_CUSTOM_MODE,
                                        mav_state(hb->status));
    } else {
        mavlink_msg_heartbeat_pack_chan(fw->cfg.robot_id, SWARM_COMPONENT_FIRMWARE, MAVLINK_COMM_0, &msg,
                                        heartbeat_type(hb->role), SWARM_NOT_AN_AUTOPILOT,
                                        SWARM_MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, hb->seq, mav_state(hb->status));
    }
    payload = (uint8_t *)_MAV_PAYLOAD_NON_CONST(&msg);
    memset(payload + msg.len, 0, HEARTBEAT_STANDARD_BYTES + 8u - msg.len);
    swarm_fw_put_u32(payload + HEARTBEAT_STANDARD_BYTES, hb->instance);
    len = HEARTBEAT_STANDARD_BYTES + 4u;
    if (firmware) {
        swarm_fw_put_u32(payload + HEARTBEAT_STANDARD_BYTES + 4u, hb->seq);
        len = (uint8_t)(len + 4u);
    }
    append(fw, &dg, &msg, trimmed(payload, len), MAVLINK_MSG_ID_HEARTBEAT_CRC);
    flush(fw, &dg);
}

static void mav_start(swarm_fw_t *fw)
{
    fw->tx_seq = 0;
    fw->stream_used = 0;
}

const swarm_fw_transport_t swarm_fw_mavlink_transport = {mav_start, mav_send_frame, mav_send_heartbeat};

/* ---- decoding one CRC-valid frame -------------------------------------------------------------- */
static void load(mavlink_message_t *msg, const uint8_t *f)
{
    /* a frame's payload into the library's message, for its decode functions (which zero-fill
     * the bytes a MAVLink 2 sender trimmed) */
    msg->len = f[1];
    msg->sysid = f[5];
    msg->compid = f[6];
    msg->msgid = (uint32_t)f[7] | ((uint32_t)f[8] << 8) | ((uint32_t)f[9] << 16);
    memcpy(_MAV_PAYLOAD_NON_CONST(msg), f + HEADER_V2, f[1]);
}

static bool is_integer_within(double v, double low, double high)
{
    return isfinite(v) && floor(v) == v && v >= low && v <= high;
}

static bool in_list(uint8_t value, const uint8_t *list, size_t n)
{
    size_t k;
    for (k = 0; k < n; k++) {
        if (list[k] == value) {
            return true;
        }
    }
    return false;
}

static void on_command(swarm_fw_t *fw, const mavlink_message_t *msg)
{
    static const uint8_t body_frames[] = SWARM_BODY_VELOCITY_FRAMES;
    static const uint8_t world_frames[] = SWARM_WORLD_VELOCITY_FRAMES;
    mavlink_set_position_target_local_ned_t sp;
    double action, hi, lo, v, w;
    bool body, world;
    uint32_t seq;
    mavlink_msg_set_position_target_local_ned_decode(msg, &sp);
    /* the destination first: a command for another robot or component is refused */
    if ((sp.target_system != SWARM_BROADCAST_ID && sp.target_system != fw->cfg.robot_id) ||
        (sp.target_component != 0 && sp.target_component != SWARM_COMPONENT_FIRMWARE)) {
        fw->counters.rejected++;
        return;
    }
    body = in_list(sp.coordinate_frame, body_frames, sizeof body_frames);
    world = in_list(sp.coordinate_frame, world_frames, sizeof world_frames);
    action = (double)sp.x - 1.0; /* x = action + 1, y and z the seq's halves (ignored by type_mask) */
    hi = sp.y;
    lo = sp.z;
    if (!(body || world) || (sp.type_mask & SWARM_WHEEL_COMMAND_REQUIRED_MASK) ||
        !is_integer_within(action, -1.0, 127.0) || !is_integer_within(hi, 0.0, 65535.0) ||
        !is_integer_within(lo, 0.0, 65535.0)) {
        fw->counters.malformed++; /* no WheelCommand can hold these fields */
        return;
    }
    seq = ((uint32_t)hi << 16) | (uint32_t)lo;
    v = sp.vx;
    if (world && !(sp.vx == 0.0f && sp.vy == 0.0f)) {
        /* a world velocity (north, east): its component along the heading of the answered frame */
        float yaw;
        if (!heading_of(fw, seq, &yaw)) {
            fw->counters.rejected++; /* before any frame with a pose: the heading is unknown */
            return;
        }
        v = (double)sp.vx * cos((double)yaw) - (double)sp.vy * sin((double)yaw);
    } else if (world) {
        v = 0.0;
    }
    w = -(double)sp.yaw_rate; /* FRD: positive yaw_rate turns clockwise */
    if (!swarm_fw_finite_within(v, SWARM_MAX_LINEAR_MPS) || !swarm_fw_finite_within(w, SWARM_MAX_ANGULAR_RADPS)) {
        fw->counters.malformed++;
        return;
    }
    swarm_fw_take_command(fw, (float)v, -sp.yaw_rate, (int8_t)action, seq);
}

static void on_heartbeat(swarm_fw_t *fw, const mavlink_message_t *msg)
{
    static const uint8_t status_of_state[] = SWARM_STATUS_OF_MAV_STATE;
    uint8_t extra[4] = {0, 0, 0, 0};
    uint8_t type = mavlink_msg_heartbeat_get_type(msg);
    uint8_t state = mavlink_msg_heartbeat_get_system_status(msg);
    uint8_t status;
    swarm_fw_heartbeat_t answer;
    if (type != SWARM_HEARTBEAT_TYPE_FIRMWARE && type != SWARM_HEARTBEAT_TYPE_RUNTIME &&
        type != SWARM_HEARTBEAT_TYPE_BRIDGE) {
        fw->counters.ignored++; /* another kind of vehicle */
        return;
    }
    if (state >= sizeof status_of_state || status_of_state[state] == 255u) {
        fw->counters.malformed++; /* no MAV_STATE */
        return;
    }
    status = status_of_state[state];
    fw->counters.heartbeats_heard++;
    if (type != SWARM_HEARTBEAT_TYPE_RUNTIME || msg->sysid != fw->cfg.robot_id) {
        return;
    }
    if (msg->len > HEARTBEAT_STANDARD_BYTES) {
        memcpy(extra, _MAV_PAYLOAD(msg) + HEARTBEAT_STANDARD_BYTES,
               msg->len - HEARTBEAT_STANDARD_BYTES < 4u ? msg->len - HEARTBEAT_STANDARD_BYTES : 4u);
    }
    if (swarm_fw_take_runtime_heartbeat(fw, mavlink_msg_heartbeat_get_custom_mode(msg), status,
                                        swarm_fw_get_u32(extra), &answer) &&
        fw->cfg.swarm_key != NULL) {
        /* signed: tell the runtime this link answers that another instance speaks for its robot,
         * so it stops and exits.  Unsigned anyone could forge that "other instance". */
        mav_send_heartbeat(fw, &answer);
    }
}

static void on_neighbour_state(swarm_fw_t *fw, const mavlink_message_t *msg)
{
    /* no record for a firmware, but checked as the reference checks it: a state that no
     * NeighbourState can be is malformed, a valid one is ignored */
    mavlink_swarm_neighbour_state_t ns;
    mavlink_msg_swarm_neighbour_state_decode(msg, &ns);
    if (ns.robot_id != msg->sysid || !swarm_fw_finite_within(ns.x, SWARM_MAX_POSITION_M) ||
        !swarm_fw_finite_within(ns.y, SWARM_MAX_POSITION_M) || !swarm_fw_finite_within(ns.yaw, SWARM_MAX_YAW_RAD)) {
        fw->counters.malformed++;
        return;
    }
    fw->counters.ignored++;
}

static void on_test_command(swarm_fw_t *fw, const mavlink_message_t *msg)
{
    mavlink_command_long_t cmd;
    mavlink_msg_command_long_decode(msg, &cmd);
    if (cmd.target_system != fw->cfg.robot_id ||
        (cmd.target_component != 0 && cmd.target_component != SWARM_COMPONENT_FIRMWARE) ||
        !swarm_fw_take_test_command(fw, cmd.command, cmd.param1)) {
        fw->counters.ignored++;
    }
}

static void track_sequence(swarm_fw_t *fw, uint8_t sysid, uint8_t compid, uint8_t seq)
{
    /* MAVLink's 8-bit header seq per sender: a jump of 1..127 is that many lost frames, a jump
     * of 128..255 a late or duplicated frame (not a loss; the expected number stays) */
    swarm_fw_sender_t *s = NULL, *slot = NULL;
    unsigned k;
    for (k = 0; k < SWARM_FW_SENDERS; k++) {
        swarm_fw_sender_t *e = &fw->senders[k];
        if (e->used && e->sysid == sysid && e->compid == compid) {
            s = e;
            break;
        }
        /* a free slot, else the sender heard longest ago */
        if (slot == NULL || (slot->used && (!e->used || (int32_t)(e->last_ms - slot->last_ms) < 0))) {
            slot = e;
        }
    }
    if (s == NULL) {
        s = slot;
        s->used = true;
        s->sysid = sysid;
        s->compid = compid;
    } else {
        uint8_t gap = (uint8_t)(seq - s->expected);
        if (gap >= 128u) {
            return;
        }
        fw->counters.dropped += gap;
    }
    s->expected = (uint8_t)(seq + 1u);
    s->last_ms = fw->now_ms;
}

static void decode_frame(swarm_fw_t *fw, const uint8_t *f, size_t n)
{
    mavlink_message_t msg;
    uint8_t sysid, compid;
    uint32_t msgid;
    if (f[0] != MAGIC_V2) {
        fw->counters.rejected++; /* MAVLink 1: this link speaks MAVLink 2 only */
        return;
    }
    sysid = f[5];
    compid = f[6];
    if (fw->cfg.swarm_key != NULL && !verify(fw, f, n, sysid, compid)) {
        fw->counters.rejected++;
        return;
    }
    if (sysid == fw->cfg.robot_id && compid == SWARM_COMPONENT_RUNTIME) {
        fw->rx_from_peer = true; /* verified, and from the peer a firmware answers */
        fw->runtime_heard = true;
    }
    if (sysid == fw->cfg.robot_id && compid == SWARM_COMPONENT_FIRMWARE) {
        fw->counters.echoes++;
        return;
    }
    track_sequence(fw, sysid, compid, f[4]);
    if (sysid < 1 || sysid > SWARM_MAX_ROBOT_ID) {
        fw->counters.ignored++; /* ground stations (255) and the like: not a robot */
        return;
    }
    load(&msg, f);
    msgid = msg.msgid;
    switch (msgid) {
    case MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED:
        on_command(fw, &msg);
        break;
    case MAVLINK_MSG_ID_HEARTBEAT:
        on_heartbeat(fw, &msg);
        break;
    case MAVLINK_MSG_ID_SWARM_NEIGHBOUR_STATE:
        on_neighbour_state(fw, &msg);
        break;
    case MAVLINK_MSG_ID_DISTANCE_SENSOR:
        /* a part of another sender's SensorFrame: a sensor id no frame has is malformed */
        if (mavlink_msg_distance_sensor_get_id(&msg) >= SWARM_N_SENSORS) {
            fw->counters.malformed++;
        } else {
            fw->counters.ignored++;
        }
        break;
    case MAVLINK_MSG_ID_COMMAND_LONG:
        on_test_command(fw, &msg);
        break;
    default:
        fw->counters.ignored++;
        break;
    }
}

/* ---- framing (runtime/links/mavlink_framer.py) ------------------------------------------------ */
static bool known_frame(const uint8_t *f, size_t n)
{
    /* complete by its length byte: known flags and message id, CRC right */
    const mavlink_msg_entry_t *entry;
    uint32_t msgid;
    size_t end;
    uint16_t crc;
    if (f[0] == MAGIC_V2) {
        if (n < HEADER_V2 + CRC_LEN || (f[2] & ~IFLAG_SIGNED)) {
            return false;
        }
        msgid = (uint32_t)f[7] | ((uint32_t)f[8] << 8) | ((uint32_t)f[9] << 16);
        end = HEADER_V2 + f[1];
    } else {
        if (n < HEADER_V1 + CRC_LEN) {
            return false;
        }
        msgid = f[5];
        end = HEADER_V1 + f[1];
    }
    entry = mavlink_get_msg_entry(msgid);
    if (entry == NULL) {
        return false; /* an unknown message: its CRC cannot be checked */
    }
    crc = crc_calculate(f + 1, (uint16_t)(end - 1));
    crc_accumulate(entry->crc_extra, &crc);
    return crc == swarm_fw_get_u16(f + end);
}

static bool header_refused(const uint8_t *buf, size_t pos, size_t n)
{
    /* a MAVLink 2 header that already rules a frame out: no copy, no CRC */
    if (buf[pos] != MAGIC_V2 || n - pos < HEADER_V2) {
        return false;
    }
    if (buf[pos + 2] & ~IFLAG_SIGNED) {
        return true;
    }
    return mavlink_get_msg_entry((uint32_t)buf[pos + 7] | ((uint32_t)buf[pos + 8] << 8) |
                                 ((uint32_t)buf[pos + 9] << 16)) == NULL;
}

/* bytes of the frame starting at buf[pos] (a magic byte); 0 until its header arrived */
static size_t frame_size(const uint8_t *buf, size_t pos, size_t n)
{
    if (buf[pos] == MAGIC_V2) {
        if (n - pos < 3) {
            return 0;
        }
        return HEADER_V2 + buf[pos + 1] + CRC_LEN + ((buf[pos + 2] & IFLAG_SIGNED) ? SIGNATURE_LEN : 0u);
    }
    if (n - pos < 2) {
        return 0;
    }
    return HEADER_V1 + buf[pos + 1] + CRC_LEN;
}

static bool is_magic(uint8_t b) { return b == MAGIC_V2 || b == MAGIC_V1; }

/* Decode the frames of buf[0..n); count the junk between them (one per run).  `final`: nothing
 * more follows (a datagram); `limited`: the per-datagram budgets apply.  Returns the bytes used
 * (a stream keeps the rest for the next receive). */
static size_t split(swarm_fw_t *fw, const uint8_t *buf, size_t n, bool final, bool limited)
{
    size_t pos = 0;
    size_t junk_from = 0;
    bool junk = false;
    unsigned frames = 0, false_starts = 0;
    while (pos < n) {
        size_t size;
        if (!is_magic(buf[pos])) {
            if (!junk) {
                junk = true;
                junk_from = pos;
            }
            while (pos < n && !is_magic(buf[pos])) {
                pos++;
            }
            continue;
        }
        if (limited && (frames >= SWARM_MAVLINK_MAX_FRAMES_PER_DATAGRAM ||
                        false_starts >= SWARM_MAVLINK_MAX_FALSE_STARTS_PER_DATAGRAM)) {
            if (junk) {
                fw->counters.malformed++;
            }
            fw->counters.malformed++; /* the rest of the datagram is dropped unparsed */
            fw->counters.over_budget++;
            return n;
        }
        size = frame_size(buf, pos, n);
        if (size == 0 || n - pos < size) {
            if (!final) {
                break; /* the start of a frame: wait for the rest */
            }
            size = 0; /* nothing more will come: a false start, or a frame cut short */
        }
        if (size == 0 || header_refused(buf, pos, n) || !known_frame(buf + pos, size)) {
            if (!junk) { /* not a frame after all: resynchronise on the next magic byte */
                junk = true;
                junk_from = pos;
            }
            pos++;
            false_starts++;
            continue;
        }
        if (junk) {
            fw->counters.malformed++;
            junk = false;
        }
        decode_frame(fw, buf + pos, size);
        pos += size;
        frames++;
    }
    if (final) {
        if ((junk ? junk_from : pos) < n) {
            fw->counters.malformed++; /* cut or corrupt bytes at the end */
        }
        return n;
    }
    if (junk) {
        if (n - junk_from <= MAX_FRAME_BYTES) {
            return junk_from; /* hold a short run of junk: one count however the reads split it */
        }
        fw->counters.malformed++;
    }
    return pos;
}

void swarm_fw_receive_datagram(swarm_fw_t *fw, const uint8_t *data, size_t n)
{
    fw->rx_from_peer = false;
    if (fw->cfg.transport != SWARM_TRANSPORT_MAVLINK) {
        return;
    }
    fw->now_ms = swarm_hal_millis(fw->cfg.hal);
    if (n > SWARM_MAVLINK_MAX_DATAGRAM_BYTES) {
        fw->counters.malformed++; /* dropped unread */
        fw->counters.oversize++;
        return;
    }
    split(fw, data, n, true, true);
}

void swarm_fw_receive_bytes(swarm_fw_t *fw, const uint8_t *data, size_t n)
{
    fw->rx_from_peer = false;
    if (fw->cfg.transport != SWARM_TRANSPORT_MAVLINK) {
        return;
    }
    fw->now_ms = swarm_hal_millis(fw->cfg.hal);
    while (n > 0) {
        size_t room = SWARM_FW_STREAM_BUFFER - fw->stream_used;
        size_t take = n < room ? n : room;
        size_t used;
        memcpy(fw->stream_buf + fw->stream_used, data, take);
        fw->stream_used += take;
        data += take;
        n -= take;
        used = split(fw, fw->stream_buf, fw->stream_used, false, false);
        if (used == 0 && fw->stream_used == SWARM_FW_STREAM_BUFFER) {
            fw->counters.malformed++; /* cannot happen with a buffer of two frames; never wedge */
            used = fw->stream_used;
        }
        memmove(fw->stream_buf, fw->stream_buf + used, fw->stream_used - used);
        fw->stream_used -= used;
    }
}

#endif /* SWARM_FW_NO_MAVLINK */
