/* fw_can.c -- the CAN transport of the reference firmware (docs/protocol_can.md).
 *
 * 29-bit identifiers (type, source, destination, authenticated bit, frame index), little-endian
 * bodies that start with the 8-bit link sequence and end with CRC-16/CCITT-FALSE over type,
 * source, destination and the body, classic multi-frame transfers (8-byte frames) or one CAN FD
 * frame, and authenticated CAN (freshness + 8 bytes of HMAC-SHA256 under the CAN key).  The
 * layouts are swarm_generated.h's, generated from the struct tables runtime/links/can_codec.py
 * packs with; the reception rules are a port of runtime/links/can_reassembly.py and can_auth.py,
 * for what a firmware receives: WheelCommands addressed to it and its runtime's Heartbeats.
 */
#include <math.h>
#include <string.h>

#include "fw_internal.h"
#include "sha256.h"

#ifndef SWARM_FW_NO_CAN

#define TYPE_MASK (0xFu << SWARM_CAN_TYPE_SHIFT)
#define SOURCE_MASK (0xFFu << SWARM_CAN_SOURCE_SHIFT)
#define DEST_MASK (0xFFu << SWARM_CAN_DEST_SHIFT)
#define EXTENDED_ID_LIMIT (1u << 29)
#define AUTH_TRAILER (SWARM_CAN_AUTH_FRESHNESS_BYTES + SWARM_CAN_AUTH_MAC_BYTES)
#define MAX_SEND_BODY (SWARM_CAN_BODY_BYTES_SENSOR_FRAME + AUTH_TRAILER)

typedef struct {
    uint8_t type, source, dest, index;
    bool authenticated;
} header_t;

typedef enum { OUTCOME_NONE, OUTCOME_RECORD, OUTCOME_MALFORMED, OUTCOME_REJECTED } outcome_t;

static uint32_t can_id_of(const header_t *h, uint8_t index)
{
    return ((uint32_t)h->type << SWARM_CAN_TYPE_SHIFT) | ((uint32_t)h->source << SWARM_CAN_SOURCE_SHIFT) |
           ((uint32_t)h->dest << SWARM_CAN_DEST_SHIFT) | (h->authenticated ? SWARM_CAN_AUTH_BIT : 0u) |
           (index & SWARM_CAN_INDEX_MASK);
}

static uint32_t key_of(const header_t *h)
{
    return ((uint32_t)h->type << 24) | ((uint32_t)h->source << 16) | ((uint32_t)h->dest << 8) |
           (h->authenticated ? 1u : 0u);
}

/* CRC-16/CCITT-FALSE: polynomial 0x1021, initial 0xFFFF, no reflection, no final XOR */
static uint16_t crc16(uint16_t crc, const uint8_t *p, size_t n)
{
    size_t i;
    unsigned b;
    for (i = 0; i < n; i++) {
        crc ^= (uint16_t)(p[i] << 8);
        for (b = 0; b < 8; b++) {
            crc = (crc & 0x8000u) ? (uint16_t)((crc << 1) ^ 0x1021u) : (uint16_t)(crc << 1);
        }
    }
    return crc;
}

static uint16_t body_crc(const header_t *h, const uint8_t *data, size_t n)
{
    uint8_t ids[3];
    ids[0] = h->type;
    ids[1] = h->source;
    ids[2] = h->dest;
    return crc16(crc16(SWARM_CAN_CRC_INIT, ids, 3), data, n);
}

static size_t plain_body_bytes(uint8_t type)
{
    switch (type) {
    case SWARM_CAN_TYPE_WHEEL_COMMAND: return SWARM_CAN_BODY_BYTES_WHEEL_COMMAND;
    case SWARM_CAN_TYPE_SENSOR_FRAME: return SWARM_CAN_BODY_BYTES_SENSOR_FRAME;
    case SWARM_CAN_TYPE_NEIGHBOUR_STATE: return SWARM_CAN_BODY_BYTES_NEIGHBOUR_STATE;
    default: return SWARM_CAN_BODY_BYTES_HEARTBEAT_FIRMWARE;
    }
}

static size_t wire_body_bytes(const header_t *h)
{
    return plain_body_bytes(h->type) + (h->authenticated ? AUTH_TRAILER : 0u);
}

static uint8_t fd_length(size_t n)
{
    static const uint8_t lengths[] = SWARM_CAN_FD_LENGTHS;
    unsigned k;
    for (k = 0; k < sizeof lengths; k++) {
        if (lengths[k] >= n) {
            return lengths[k];
        }
    }
    return SWARM_CAN_FD_PAYLOAD_BYTES;
}

/* MAC: the first 8 bytes of HMAC-SHA256(CAN key, type, source, destination, F as uint64 LE, payload) */
static void mac_of(const swarm_fw_t *fw, const header_t *h, int64_t freshness, const uint8_t *payload, size_t n,
                   uint8_t mac[SWARM_SHA256_BYTES])
{
    uint8_t ids[3];
    uint8_t f64[8];
    swarm_bytes_t parts[3];
    ids[0] = h->type;
    ids[1] = h->source;
    ids[2] = h->dest;
    swarm_fw_put_u64(f64, (uint64_t)freshness);
    parts[0].data = ids;
    parts[0].n = 3;
    parts[1].data = f64;
    parts[1].n = 8;
    parts[2].data = payload;
    parts[2].n = n;
    swarm_hmac_sha256(fw->can_key, sizeof fw->can_key, parts, 3, mac);
}

/* ---- sending ----------------------------------------------------------------------------------- */
static void put_f32(uint8_t *p, float v)
{
    uint32_t bits;
    memcpy(&bits, &v, 4);
    swarm_fw_put_u32(p, bits);
}

static void put_f64(uint8_t *p, double v)
{
    uint64_t bits;
    memcpy(&bits, &v, 8);
    swarm_fw_put_u64(p, bits);
}

static void send_body(swarm_fw_t *fw, header_t *h, uint8_t *body, size_t payload_n)
{
    /* body[0..payload_n) is the payload; seal it (authenticated), add the CRC, cut it into frames */
    bool fd = fw->cfg.transport == SWARM_TRANSPORT_CAN_FD;
    size_t n = payload_n;
    size_t k;
    h->authenticated = fw->cfg.swarm_key != NULL;
    if (h->authenticated) {
        /* freshness: this stream's UNIX milliseconds, strictly increasing */
        uint8_t mac[SWARM_SHA256_BYTES];
        uint64_t now = swarm_hal_unix_ms(fw->cfg.hal);
        uint64_t *last = &fw->can_tx_freshness[h->type & 7u];
        uint64_t value = now > *last ? now : *last + 1u;
        *last = value;
        swarm_fw_put_u32(body + n, (uint32_t)value);
        mac_of(fw, h, (int64_t)value, body, payload_n, mac);
        memcpy(body + n + SWARM_CAN_AUTH_FRESHNESS_BYTES, mac, SWARM_CAN_AUTH_MAC_BYTES);
        n += AUTH_TRAILER;
    }
    swarm_fw_put_u16(body + n, body_crc(h, body, n));
    n += SWARM_CAN_CRC_BYTES;
    if (fd) {
        uint8_t frame[SWARM_CAN_FD_PAYLOAD_BYTES];
        uint8_t len = fd_length(n);
        memset(frame, 0, sizeof frame);
        memcpy(frame, body, n);
        if (!swarm_hal_can_send(fw->cfg.hal, can_id_of(h, 0), frame, len, true)) {
            fw->counters.send_errors++;
        }
        return;
    }
    for (k = 0; k * SWARM_CAN_CLASSIC_PAYLOAD_BYTES < n; k++) {
        size_t off = k * SWARM_CAN_CLASSIC_PAYLOAD_BYTES;
        size_t len = n - off < SWARM_CAN_CLASSIC_PAYLOAD_BYTES ? n - off : SWARM_CAN_CLASSIC_PAYLOAD_BYTES;
        if (!swarm_hal_can_send(fw->cfg.hal, can_id_of(h, (uint8_t)k), body + off, (uint8_t)len, false)) {
            fw->counters.send_errors++;
            return; /* the rest of a broken transfer is worth nothing */
        }
    }
}

static uint8_t next_link_seq(swarm_fw_t *fw, uint8_t type) { return fw->can_tx_seq[type & 7u]++; }

static void can_send_frame(swarm_fw_t *fw, const swarm_fw_frame_t *frame)
{
    uint8_t body[MAX_SEND_BODY];
    header_t h;
    unsigned k;
    h.type = SWARM_CAN_TYPE_SENSOR_FRAME;
    h.source = h.dest = fw->cfg.robot_id;
    h.index = 0;
    body[SWARM_CAN_SENSOR_LINK_SEQ_OFFSET] = next_link_seq(fw, h.type);
    swarm_fw_put_u32(body + SWARM_CAN_SENSOR_SEQ_OFFSET, frame->seq);
    put_f64(body + SWARM_CAN_SENSOR_TIME_S_OFFSET, (double)frame->time_ms / 1000.0);
    for (k = 0; k < SWARM_N_SENSORS; k++) {
        swarm_fw_put_u16(body + SWARM_CAN_SENSOR_READINGS_OFFSET + 2 * k, frame->counts[k]);
    }
    put_f32(body + SWARM_CAN_SENSOR_POSE_OFFSET, frame->x_m);
    put_f32(body + SWARM_CAN_SENSOR_POSE_OFFSET + 4, frame->y_m);
    put_f32(body + SWARM_CAN_SENSOR_POSE_OFFSET + 8, frame->yaw_rad);
    body[SWARM_CAN_SENSOR_FLAGS_OFFSET] = (uint8_t)((frame->pose_valid ? 1u : 0u) | ((unsigned)frame->status << 1));
    send_body(fw, &h, body, SWARM_CAN_SENSOR_PAYLOAD_BYTES);
}

static void can_send_heartbeat(swarm_fw_t *fw, const swarm_fw_heartbeat_t *hb)
{
    uint8_t body[SWARM_CAN_HEART_PAYLOAD_BYTES + AUTH_TRAILER + SWARM_CAN_CRC_BYTES];
    header_t h;
    h.type = SWARM_CAN_TYPE_HEARTBEAT_FIRMWARE; /* the firmware's heartbeat, to its own runtime */
    h.source = h.dest = fw->cfg.robot_id;
    h.index = 0;
    body[SWARM_CAN_HEART_LINK_SEQ_OFFSET] = next_link_seq(fw, h.type);
    swarm_fw_put_u32(body + SWARM_CAN_HEART_SEQ_OFFSET, hb->seq);
    body[SWARM_CAN_HEART_STATUS_OFFSET] = hb->status;
    swarm_fw_put_u32(body + SWARM_CAN_HEART_INSTANCE_OFFSET, hb->instance);
    send_body(fw, &h, body, SWARM_CAN_HEART_PAYLOAD_BYTES);
}

static void can_start(swarm_fw_t *fw)
{
    if (fw->cfg.swarm_key != NULL) {
        /* the CAN key: HMAC-SHA256(swarm key, label), so no MAC of one transport is valid on the other */
        static const char label[] = SWARM_CAN_AUTH_KEY_LABEL;
        swarm_bytes_t part;
        part.data = label;
        part.n = sizeof label - 1u;
        swarm_hmac_sha256(fw->cfg.swarm_key, 32, &part, 1, fw->can_key);
    }
}

const swarm_fw_transport_t swarm_fw_can_transport = {can_start, can_send_frame, can_send_heartbeat};

/* ---- records ----------------------------------------------------------------------------------- */
static swarm_fw_can_stream_t *rx_stream(swarm_fw_t *fw, uint8_t type, uint8_t source)
{
    swarm_fw_can_stream_t *slot = NULL;
    unsigned k;
    for (k = 0; k < SWARM_FW_CAN_RX_STREAMS; k++) {
        swarm_fw_can_stream_t *s = &fw->can_streams[k];
        if (s->used && s->type == type && s->source == source) {
            return s;
        }
        if (slot == NULL || (slot->used && (!s->used || (int32_t)(s->touched - slot->touched) < 0))) {
            slot = s;
        }
    }
    memset(slot, 0, sizeof *slot);
    slot->used = true;
    slot->type = type;
    slot->source = source;
    return slot;
}

/* authenticated: window, replay, MAC, in that order; the stream's state moves last.  `sealed` is
 * the body without its CRC; returns false to refuse. */
static bool open_sealed(swarm_fw_t *fw, const header_t *h, const uint8_t *sealed, size_t n)
{
    uint8_t mac[SWARM_SHA256_BYTES];
    size_t payload_n = n - AUTH_TRAILER;
    uint32_t low = swarm_fw_get_u32(sealed + payload_n);
    int64_t now = (int64_t)swarm_hal_unix_ms(fw->cfg.hal);
    /* the full value: the one with these low 32 bits nearest this clock */
    int64_t value = now + (int32_t)(low - (uint32_t)now);
    swarm_fw_can_stream_t *stream;
    if (value < now - SWARM_CAN_AUTH_WINDOW_MS || value > now + SWARM_CAN_AUTH_WINDOW_MS) {
        return false; /* stale, or from a clock running ahead */
    }
    stream = rx_stream(fw, h->type, h->source);
    if (stream->have_freshness && value <= stream->last_freshness) {
        return false; /* replayed */
    }
    mac_of(fw, h, value, sealed, payload_n, mac);
    if (!swarm_equal_ct(mac, sealed + payload_n + SWARM_CAN_AUTH_FRESHNESS_BYTES, SWARM_CAN_AUTH_MAC_BYTES)) {
        return false; /* forged, or sealed with another key */
    }
    stream->have_freshness = true;
    stream->last_freshness = value;
    return true;
}

/* A complete, CRC- and MAC-checked payload -> a record, as can_codec.decode_payload checks it. */
static outcome_t check_payload(const header_t *h, const uint8_t *p)
{
    if (h->type == SWARM_CAN_TYPE_WHEEL_COMMAND) {
        double v = (int16_t)swarm_fw_get_u16(p + SWARM_CAN_WHEEL_LINEAR_OFFSET) / (double)SWARM_CAN_LINEAR_PER_MPS;
        double w = (int16_t)swarm_fw_get_u16(p + SWARM_CAN_WHEEL_ANGULAR_OFFSET) / (double)SWARM_CAN_ANGULAR_PER_RADPS;
        int8_t action = (int8_t)p[SWARM_CAN_WHEEL_ACTION_OFFSET];
        if (h->dest == SWARM_BROADCAST_ID || fabs(v) > SWARM_MAX_LINEAR_MPS || fabs(w) > SWARM_MAX_ANGULAR_RADPS ||
            action < -1) {
            return OUTCOME_MALFORMED;
        }
        return OUTCOME_RECORD;
    }
    /* a runtime Heartbeat: its status must be a robot status */
    return p[SWARM_CAN_HEART_STATUS_OFFSET] > SWARM_STATUS_MAX ? OUTCOME_MALFORMED : OUTCOME_RECORD;
}

/* The link sequence (can_reassembly.SequenceTracker): losses counted; unauthenticated, an exact
 * repeat of a record accepted under the same number among the last 16 is refused. */
static bool observe(swarm_fw_t *fw, const header_t *h, const uint8_t *p)
{
    swarm_fw_can_stream_t *s = rx_stream(fw, h->type, h->source);
    uint8_t lseq = p[0];
    const uint8_t *record = p + 1;
    unsigned k;
    s->touched = ++fw->can_clock;
    if (s->have_last) {
        uint8_t step = (uint8_t)(lseq - s->last);
        if (fw->cfg.swarm_key == NULL) {
            for (k = 0; k < s->recent_n; k++) {
                if (s->recent_seq[k] == lseq && memcmp(s->recent_record[k], record, SWARM_FW_CAN_RECORD_BYTES) == 0) {
                    return false; /* a duplicate, or a replay */
                }
            }
        }
        if (step >= 1 && step <= SWARM_CAN_LINK_SEQ_MODULUS / 2) {
            fw->counters.dropped += (uint32_t)(step - 1u);
            s->last = lseq;
        } else if (step != 0 && step < SWARM_CAN_LINK_SEQ_MODULUS - SWARM_CAN_STALE_WINDOW) {
            s->last = lseq; /* far behind: the sender restarted */
        }
    } else {
        s->have_last = true;
        s->last = lseq;
    }
    /* remember it under its number (the newest last), at most the last 16 */
    for (k = 0; k < s->recent_n; k++) {
        if (s->recent_seq[k] == lseq) {
            memmove(&s->recent_seq[k], &s->recent_seq[k + 1], s->recent_n - k - 1u);
            memmove(s->recent_record[k], s->recent_record[k + 1], (s->recent_n - k - 1u) * SWARM_FW_CAN_RECORD_BYTES);
            s->recent_n--;
            break;
        }
    }
    if (s->recent_n == SWARM_CAN_STALE_WINDOW) {
        memmove(&s->recent_seq[0], &s->recent_seq[1], SWARM_CAN_STALE_WINDOW - 1u);
        memmove(s->recent_record[0], s->recent_record[1], (SWARM_CAN_STALE_WINDOW - 1u) * SWARM_FW_CAN_RECORD_BYTES);
        s->recent_n--;
    }
    s->recent_seq[s->recent_n] = lseq;
    memcpy(s->recent_record[s->recent_n], record, SWARM_FW_CAN_RECORD_BYTES);
    s->recent_n++;
    return true;
}

static void deliver(swarm_fw_t *fw, const header_t *h, const uint8_t *p)
{
    if (!observe(fw, h, p)) {
        fw->counters.rejected++;
        return;
    }
    fw->runtime_heard = true; /* a command or a runtime heartbeat of this robot: its runtime */
    if (h->type == SWARM_CAN_TYPE_WHEEL_COMMAND) {
        int16_t lin = (int16_t)swarm_fw_get_u16(p + SWARM_CAN_WHEEL_LINEAR_OFFSET);
        int16_t ang = (int16_t)swarm_fw_get_u16(p + SWARM_CAN_WHEEL_ANGULAR_OFFSET);
        swarm_fw_take_command(fw, (float)(lin / (double)SWARM_CAN_LINEAR_PER_MPS),
                              (float)(ang / (double)SWARM_CAN_ANGULAR_PER_RADPS),
                              (int8_t)p[SWARM_CAN_WHEEL_ACTION_OFFSET], swarm_fw_get_u32(p + SWARM_CAN_WHEEL_SEQ_OFFSET));
    } else {
        swarm_fw_heartbeat_t unused;
        fw->counters.heartbeats_heard++;
        /* on CAN the firmware only reports a duplicate: an answer would be heard back on the bus */
        (void)swarm_fw_take_runtime_heartbeat(fw, swarm_fw_get_u32(p + SWARM_CAN_HEART_SEQ_OFFSET),
                                              p[SWARM_CAN_HEART_STATUS_OFFSET],
                                              swarm_fw_get_u32(p + SWARM_CAN_HEART_INSTANCE_OFFSET), &unused);
    }
}

/* A whole body: CRC, (authenticated) freshness and MAC, fields.  The payload is copied to `payload`. */
static outcome_t finish(swarm_fw_t *fw, const header_t *h, const uint8_t *body, size_t n, uint8_t *payload)
{
    size_t covered = n - SWARM_CAN_CRC_BYTES;
    if (body_crc(h, body, covered) != swarm_fw_get_u16(body + covered)) {
        return OUTCOME_MALFORMED;
    }
    if (h->authenticated) {
        if (!open_sealed(fw, h, body, covered)) {
            return OUTCOME_REJECTED;
        }
        covered -= AUTH_TRAILER;
    }
    memcpy(payload, body, covered);
    return check_payload(h, payload);
}

/* ---- reassembly (can_reassembly.Reassembler, for the streams a firmware reads) ----------------- */
/* A pool of SWARM_FW_CAN_TRANSFERS partial transfers shared by every (type, source, destination,
 * authenticated) key, at most SWARM_CAN_TRANSFERS_PER_STREAM of one key side by side; when the
 * pool is full the oldest transfer goes (counted), as the reference drops its oldest beyond
 * max_partials.  Broken keys (damage counted once) in a table of SWARM_FW_CAN_BROKEN. */
static void drop_transfer(swarm_fw_t *fw, swarm_fw_can_partial_t *t, bool count)
{
    if (count && !t->counted) {
        fw->counters.malformed++; /* a transfer that never completed */
    }
    t->used = false;
}

static void expire(swarm_fw_t *fw, uint32_t now)
{
    unsigned k;
    for (k = 0; k < SWARM_FW_CAN_TRANSFERS; k++) {
        swarm_fw_can_partial_t *t = &fw->can_partials[k];
        if (t->used && now - t->started_ms > SWARM_CAN_REASSEMBLY_TIMEOUT_MS) {
            drop_transfer(fw, t, true);
        }
    }
    for (k = 0; k < SWARM_FW_CAN_BROKEN; k++) {
        swarm_fw_can_broken_t *b = &fw->can_broken[k];
        if (b->used && now - b->since_ms > SWARM_CAN_REASSEMBLY_TIMEOUT_MS) {
            b->used = false;
        }
    }
}

static swarm_fw_can_broken_t *broken_entry(swarm_fw_t *fw, uint32_t key)
{
    unsigned k;
    for (k = 0; k < SWARM_FW_CAN_BROKEN; k++) {
        if (fw->can_broken[k].used && fw->can_broken[k].key == key) {
            return &fw->can_broken[k];
        }
    }
    return NULL;
}

static void clear_broken(swarm_fw_t *fw, uint32_t key)
{
    swarm_fw_can_broken_t *b = broken_entry(fw, key);
    if (b != NULL) {
        b->used = false;
    }
}

static void mark_broken(swarm_fw_t *fw, uint32_t key, uint32_t now)
{
    /* the stream's damage is counted once: its waiting transfers will not be counted again */
    swarm_fw_can_broken_t *slot = broken_entry(fw, key);
    unsigned k;
    if (slot == NULL) {
        for (k = 0; k < SWARM_FW_CAN_BROKEN; k++) {
            swarm_fw_can_broken_t *b = &fw->can_broken[k];
            if (slot == NULL || (slot->used && (!b->used || (int32_t)(b->serial - slot->serial) < 0))) {
                slot = b; /* a free entry, else the oldest mark */
            }
        }
    }
    slot->used = true;
    slot->key = key;
    slot->since_ms = now;
    slot->serial = ++fw->can_serial;
    for (k = 0; k < SWARM_FW_CAN_TRANSFERS; k++) {
        if (fw->can_partials[k].used && fw->can_partials[k].key == key) {
            fw->can_partials[k].counted = true;
        }
    }
}

static void start_transfer(swarm_fw_t *fw, uint32_t key, const uint8_t *data, uint32_t now)
{
    swarm_fw_can_partial_t *free_slot = NULL, *least = NULL, *oldest = NULL, *t;
    unsigned k, of_key = 0;
    for (k = 0; k < SWARM_FW_CAN_TRANSFERS; k++) {
        swarm_fw_can_partial_t *e = &fw->can_partials[k];
        if (!e->used) {
            if (free_slot == NULL) {
                free_slot = e;
            }
            continue;
        }
        if (oldest == NULL || (int32_t)(e->serial - oldest->serial) < 0) {
            oldest = e;
        }
        if (e->key != key) {
            continue;
        }
        of_key++;
        /* the least advanced of the key's transfers, the oldest of equals */
        if (least == NULL || e->next_index < least->next_index ||
            (e->next_index == least->next_index && (int32_t)(e->serial - least->serial) < 0)) {
            least = e;
        }
    }
    if (of_key >= SWARM_CAN_TRANSFERS_PER_STREAM) {
        drop_transfer(fw, least, true);
        t = least;
    } else if (free_slot != NULL) {
        t = free_slot;
    } else {
        drop_transfer(fw, oldest, true); /* the pool is full: the oldest transfer goes */
        t = oldest;
    }
    memset(t, 0, sizeof *t);
    t->used = true;
    t->key = key;
    t->next_index = 1;
    t->started_ms = now;
    t->serial = ++fw->can_serial;
    memcpy(t->body, data, SWARM_CAN_CLASSIC_PAYLOAD_BYTES);
    t->have = SWARM_CAN_CLASSIC_PAYLOAD_BYTES;
}

static void on_outcome(swarm_fw_t *fw, outcome_t outcome, const header_t *h, const uint8_t *payload)
{
    if (outcome == OUTCOME_RECORD) {
        deliver(fw, h, payload);
    } else if (outcome == OUTCOME_MALFORMED) {
        fw->counters.malformed++;
    } else if (outcome == OUTCOME_REJECTED) {
        fw->counters.rejected++;
    }
}

static void first_frame(swarm_fw_t *fw, const header_t *h, const uint8_t *data, uint8_t len, uint32_t now)
{
    size_t need = wire_body_bytes(h);
    uint8_t payload[SWARM_FW_CAN_MAX_BODY];
    clear_broken(fw, key_of(h));
    if (len == need || (need > SWARM_CAN_CLASSIC_PAYLOAD_BYTES && len == fd_length(need))) {
        /* the whole body in one frame (CAN FD; padding ignored) */
        on_outcome(fw, finish(fw, h, data, need, payload), h, payload);
        return;
    }
    if (need > SWARM_CAN_CLASSIC_PAYLOAD_BYTES && len == SWARM_CAN_CLASSIC_PAYLOAD_BYTES) {
        start_transfer(fw, key_of(h), data, now);
        return;
    }
    mark_broken(fw, key_of(h), now);
    fw->counters.malformed++; /* a first frame of the wrong length */
}

static void continuation(swarm_fw_t *fw, const header_t *h, const uint8_t *data, uint8_t len, uint32_t now)
{
    size_t need = wire_body_bytes(h);
    uint32_t key = key_of(h);
    long expected = (long)need - (long)SWARM_CAN_CLASSIC_PAYLOAD_BYTES * h->index;
    swarm_fw_can_partial_t *waiting[SWARM_FW_CAN_TRANSFERS];
    unsigned n_waiting = 0, k, d, e;
    if (expected > SWARM_CAN_CLASSIC_PAYLOAD_BYTES) {
        expected = SWARM_CAN_CLASSIC_PAYLOAD_BYTES;
    }
    for (k = 0; k < SWARM_FW_CAN_TRANSFERS; k++) {
        swarm_fw_can_partial_t *t = &fw->can_partials[k];
        if (t->used && t->key == key && t->next_index == h->index) {
            waiting[n_waiting++] = t;
        }
    }
    /* in start order, as the reference keeps them: the first genuine one to complete wins */
    for (d = 1; d < n_waiting; d++) {
        for (e = d; e > 0 && (int32_t)(waiting[e]->serial - waiting[e - 1]->serial) < 0; e--) {
            swarm_fw_can_partial_t *tmp = waiting[e];
            waiting[e] = waiting[e - 1];
            waiting[e - 1] = tmp;
        }
    }
    if (n_waiting > 0 && (long)len == expected) {
        /* every transfer waiting for this index takes it; the CRC (and MAC) decide at the end */
        uint8_t payload[SWARM_FW_CAN_MAX_BODY], result[SWARM_FW_CAN_MAX_BODY];
        bool have_result = false;
        for (d = 0; d < n_waiting; d++) {
            swarm_fw_can_partial_t *t = waiting[d];
            outcome_t o;
            memcpy(t->body + t->have, data, len);
            t->have = (uint8_t)(t->have + len);
            t->next_index++;
            if (t->have < need) {
                continue;
            }
            drop_transfer(fw, t, false);
            o = finish(fw, h, t->body, need, payload);
            if (o != OUTCOME_RECORD) {
                if (!t->counted) {
                    on_outcome(fw, o, h, NULL); /* a transfer that fails its CRC or MAC: counted once */
                }
            } else if (!have_result) {
                have_result = true;
                memcpy(result, payload, sizeof payload);
            } else {
                fw->counters.malformed++; /* a second valid record on one frame: only a forger's CRC does that */
            }
        }
        if (have_result) {
            deliver(fw, h, result);
        }
        return;
    }
    if (broken_entry(fw, key) != NULL) {
        return; /* this stream's damage is already counted */
    }
    mark_broken(fw, key, now);
    fw->counters.malformed++; /* out of order, without a first frame, or of the wrong length */
}

/* The acceptance filters a firmware endpoint installs (can_codec.acceptance_filters, role
 * firmware): anything else never reaches it, uncounted, as the kernel or python-can drops it. */
static bool passes_filters(const swarm_fw_t *fw, uint32_t id)
{
    uint32_t me = fw->cfg.robot_id;
    uint32_t type = (id & TYPE_MASK) >> SWARM_CAN_TYPE_SHIFT;
    bool keyed = fw->cfg.swarm_key != NULL;
    if (id & SWARM_CAN_RESERVED_MASK) {
        return false;
    }
    if (!keyed && (id & SWARM_CAN_AUTH_BIT)) {
        return false;
    }
    if (type == SWARM_CAN_TYPE_WHEEL_COMMAND) {
        return ((id & DEST_MASK) >> SWARM_CAN_DEST_SHIFT) == me;
    }
    if (type == SWARM_CAN_TYPE_HEARTBEAT_RUNTIME) {
        return ((id & SOURCE_MASK) >> SWARM_CAN_SOURCE_SHIFT) == me;
    }
    return false;
}

void swarm_fw_receive_can(swarm_fw_t *fw, uint32_t can_id, const uint8_t *data, uint8_t len, bool fd)
{
    uint32_t now;
    header_t h;
    if (fw->cfg.transport == SWARM_TRANSPORT_MAVLINK) {
        return;
    }
    now = swarm_hal_millis(fw->cfg.hal);
    fw->now_ms = now;
    expire(fw, now); /* whatever the frame: the reference's link expires transfers at every receive */
    if (len > SWARM_CAN_FD_PAYLOAD_BYTES || (!fd && len > SWARM_CAN_CLASSIC_PAYLOAD_BYTES)) {
        fw->counters.malformed++; /* no CAN frame is that long */
        return;
    }
    if (can_id >= EXTENDED_ID_LIMIT || !passes_filters(fw, can_id)) {
        return;
    }
    h.type = (uint8_t)((can_id & TYPE_MASK) >> SWARM_CAN_TYPE_SHIFT);
    h.source = (uint8_t)((can_id & SOURCE_MASK) >> SWARM_CAN_SOURCE_SHIFT);
    h.dest = (uint8_t)((can_id & DEST_MASK) >> SWARM_CAN_DEST_SHIFT);
    h.index = (uint8_t)(can_id & SWARM_CAN_INDEX_MASK);
    h.authenticated = (can_id & SWARM_CAN_AUTH_BIT) != 0;
    if (h.source < 1 || h.source > SWARM_MAX_ROBOT_ID || h.dest > SWARM_MAX_ROBOT_ID) {
        fw->counters.malformed++; /* an identifier that follows no layout */
        return;
    }
    if (h.type == SWARM_CAN_TYPE_WHEEL_COMMAND && h.source != fw->cfg.robot_id) {
        if (h.index == 0) {
            fw->counters.rejected++; /* only this robot's own runtime may command it; counted once */
        }
        return;
    }
    if (h.authenticated != (fw->cfg.swarm_key != NULL)) {
        if (h.index == 0) {
            fw->counters.rejected++; /* keyed, an unauthenticated record is refused at its first frame */
        }
        return;
    }
    if (h.index == 0) {
        first_frame(fw, &h, data, len, now);
    } else {
        continuation(fw, &h, data, len, now);
    }
}

#endif /* SWARM_FW_NO_CAN */
