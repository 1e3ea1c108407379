/* can_udp.c -- CAN frames in python-can's udp_multicast wire format: one msgpack map per datagram.
 *
 * python-can (can/interfaces/udp_multicast/utils.py) sends a can.Message as the msgpack map of
 * its fields, in this order: timestamp, arbitration_id, is_extended_id, is_remote_frame,
 * is_error_frame, channel, dlc, data (bin), is_fd, bitrate_switch, error_state_indicator.  The
 * stand-in robot speaks it so that it shares a bus with python-can endpoints (swarm-runtime
 * --firmware-link can:udp_multicast:...).  Only what such a map can hold is decoded; anything
 * else is not a frame (the caller counts it as malformed, as python-can raises on it).
 */
#define _DEFAULT_SOURCE /* sockets and multicast beside C99 */
#include <string.h>

#include "standin.h"

/* ---- writing ------------------------------------------------------------------------------------ */
typedef struct {
    uint8_t *p;
    size_t n, cap;
    bool overflow;
} writer_t;

static void put(writer_t *w, uint8_t b)
{
    if (w->n < w->cap) {
        w->p[w->n++] = b;
    } else {
        w->overflow = true;
    }
}

static void put_be(writer_t *w, uint64_t v, unsigned bytes)
{
    while (bytes-- > 0) {
        put(w, (uint8_t)(v >> (8 * bytes)));
    }
}

static void put_str(writer_t *w, const char *s)
{
    size_t n = strlen(s);
    put(w, (uint8_t)(0xA0u | n)); /* fixstr: every key is shorter than 32 */
    while (*s) {
        put(w, (uint8_t)*s++);
    }
}

static void put_bool(writer_t *w, bool b) { put(w, b ? 0xC3u : 0xC2u); }

static void put_uint(writer_t *w, uint32_t v)
{
    if (v < 128u) {
        put(w, (uint8_t)v);
    } else if (v < 256u) {
        put(w, 0xCCu);
        put(w, (uint8_t)v);
    } else if (v < 65536u) {
        put(w, 0xCDu);
        put_be(w, v, 2);
    } else {
        put(w, 0xCEu);
        put_be(w, v, 4);
    }
}

size_t can_udp_pack(uint8_t *out, size_t cap, uint32_t can_id, const uint8_t *data, uint8_t len, bool fd,
                    double timestamp)
{
    writer_t w;
    uint64_t bits;
    uint8_t k;
    w.p = out;
    w.n = 0;
    w.cap = cap;
    w.overflow = false;
    put(&w, 0x8Bu); /* a map of 11 */
    put_str(&w, "timestamp");
    put(&w, 0xCBu);
    memcpy(&bits, &timestamp, 8);
    put_be(&w, bits, 8);
    put_str(&w, "arbitration_id");
    put_uint(&w, can_id);
    put_str(&w, "is_extended_id");
    put_bool(&w, true);
    put_str(&w, "is_remote_frame");
    put_bool(&w, false);
    put_str(&w, "is_error_frame");
    put_bool(&w, false);
    put_str(&w, "channel");
    put(&w, 0xC0u);
    put_str(&w, "dlc");
    put_uint(&w, len);
    put_str(&w, "data");
    put(&w, 0xC4u);
    put(&w, len);
    for (k = 0; k < len; k++) {
        put(&w, data[k]);
    }
    put_str(&w, "is_fd");
    put_bool(&w, fd);
    put_str(&w, "bitrate_switch");
    put_bool(&w, false);
    put_str(&w, "error_state_indicator");
    put_bool(&w, false);
    return w.overflow ? 0 : w.n;
}

/* ---- reading ------------------------------------------------------------------------------------ */
typedef struct {
    const uint8_t *p;
    size_t n, at;
} reader_t;

typedef enum { V_NIL, V_BOOL, V_INT, V_FLOAT, V_STR, V_BIN } kind_t;

typedef struct {
    kind_t kind;
    int64_t i;          /* V_INT, V_BOOL */
    const uint8_t *raw; /* V_STR, V_BIN */
    size_t raw_n;
} value_t;

static bool take(reader_t *r, size_t n, const uint8_t **out)
{
    if (r->n - r->at < n) {
        return false;
    }
    *out = r->p + r->at;
    r->at += n;
    return true;
}

static bool take_be(reader_t *r, unsigned bytes, uint64_t *v)
{
    const uint8_t *p;
    unsigned k;
    if (!take(r, bytes, &p)) {
        return false;
    }
    *v = 0;
    for (k = 0; k < bytes; k++) {
        *v = (*v << 8) | p[k];
    }
    return true;
}

static bool read_value(reader_t *r, value_t *v)
{
    const uint8_t *p;
    uint64_t u;
    uint8_t b;
    size_t n;
    if (!take(r, 1, &p)) {
        return false;
    }
    b = *p;
    memset(v, 0, sizeof *v);
    if (b <= 0x7Fu) { v->kind = V_INT; v->i = b; return true; }
    if (b >= 0xE0u) { v->kind = V_INT; v->i = (int8_t)b; return true; }
    if ((b & 0xE0u) == 0xA0u) { n = b & 0x1Fu; goto string; }
    switch (b) {
    case 0xC0: v->kind = V_NIL; return true;
    case 0xC2: case 0xC3: v->kind = V_BOOL; v->i = b == 0xC3; return true;
    case 0xC4: if (!take_be(r, 1, &u)) return false; n = (size_t)u; goto binary;
    case 0xC5: if (!take_be(r, 2, &u)) return false; n = (size_t)u; goto binary;
    case 0xCA: v->kind = V_FLOAT; return take(r, 4, &p);
    case 0xCB: v->kind = V_FLOAT; return take(r, 8, &p);
    case 0xCC: v->kind = V_INT; if (!take_be(r, 1, &u)) return false; v->i = (int64_t)u; return true;
    case 0xCD: v->kind = V_INT; if (!take_be(r, 2, &u)) return false; v->i = (int64_t)u; return true;
    case 0xCE: v->kind = V_INT; if (!take_be(r, 4, &u)) return false; v->i = (int64_t)u; return true;
    case 0xCF: v->kind = V_INT; if (!take_be(r, 8, &u) || u > INT64_MAX) return false; v->i = (int64_t)u; return true;
    case 0xD0: v->kind = V_INT; if (!take_be(r, 1, &u)) return false; v->i = (int8_t)u; return true;
    case 0xD1: v->kind = V_INT; if (!take_be(r, 2, &u)) return false; v->i = (int16_t)u; return true;
    case 0xD2: v->kind = V_INT; if (!take_be(r, 4, &u)) return false; v->i = (int32_t)u; return true;
    case 0xD3: v->kind = V_INT; if (!take_be(r, 8, &u)) return false; v->i = (int64_t)u; return true;
    case 0xD9: if (!take_be(r, 1, &u)) return false; n = (size_t)u; goto string;
    case 0xDA: if (!take_be(r, 2, &u)) return false; n = (size_t)u; goto string;
    default: return false; /* arrays, maps, extensions: no field of a can.Message is one */
    }
string:
    v->kind = V_STR;
    v->raw_n = n;
    return take(r, n, &v->raw);
binary:
    v->kind = V_BIN;
    v->raw_n = n;
    return take(r, n, &v->raw);
}

static bool key_is(const value_t *k, const char *name)
{
    return k->kind == V_STR && k->raw_n == strlen(name) && memcmp(k->raw, name, k->raw_n) == 0;
}

int can_udp_unpack(const uint8_t *in, size_t n, uint32_t *can_id, uint8_t *data, uint8_t *len, bool *fd)
{
    static const char *const known[] = {"timestamp", "channel", "bitrate_switch", "error_state_indicator", "is_rx"};
    reader_t r;
    size_t entries, k, j;
    int64_t id = 0, dlc = -1;
    bool extended = true, remote = false, error = false;
    uint8_t head;
    r.p = in;
    r.n = n;
    r.at = 0;
    *fd = false;
    *len = 0;
    if (n < 1) {
        return -1;
    }
    head = in[0];
    if ((head & 0xF0u) == 0x80u) {
        entries = head & 0x0Fu;
        r.at = 1;
    } else if (head == 0xDEu && n >= 3) {
        entries = ((size_t)in[1] << 8) | in[2];
        r.at = 3;
    } else {
        return -1;
    }
    for (k = 0; k < entries; k++) {
        value_t key, v;
        bool ok = false;
        if (!read_value(&r, &key) || !read_value(&r, &v)) {
            return -1;
        }
        if (key_is(&key, "arbitration_id") && v.kind == V_INT) {
            id = v.i;
            ok = true;
        } else if (key_is(&key, "is_extended_id") && v.kind == V_BOOL) {
            extended = v.i != 0;
            ok = true;
        } else if (key_is(&key, "is_remote_frame") && v.kind == V_BOOL) {
            remote = v.i != 0;
            ok = true;
        } else if (key_is(&key, "is_error_frame") && v.kind == V_BOOL) {
            error = v.i != 0;
            ok = true;
        } else if (key_is(&key, "is_fd") && v.kind == V_BOOL) {
            *fd = v.i != 0;
            ok = true;
        } else if (key_is(&key, "dlc") && v.kind == V_INT) {
            dlc = v.i;
            ok = true;
        } else if (key_is(&key, "data") && (v.kind == V_BIN || v.kind == V_NIL)) {
            if (v.raw_n > SWARM_CAN_FD_PAYLOAD_BYTES) {
                return -1;
            }
            memcpy(data, v.raw, v.raw_n);
            *len = (uint8_t)v.raw_n;
            ok = true;
        } else {
            for (j = 0; j < sizeof known / sizeof known[0]; j++) {
                ok = ok || key_is(&key, known[j]); /* fields that do not matter here */
            }
        }
        if (!ok) {
            return -1; /* python-can refuses a field it does not know, or of the wrong type */
        }
    }
    if (r.at != n || id < 0 || id >= (extended ? (1 << 29) : (1 << 11))) {
        return -1;
    }
    /* can.Message(check=True): the DLC is the data's length; classic frames carry at most 8 bytes */
    if (!remote && dlc >= 0 && dlc != *len) {
        return -1;
    }
    if (!*fd && *len > SWARM_CAN_CLASSIC_PAYLOAD_BYTES) {
        return -1;
    }
    if (!extended || remote || error) {
        return 0;
    }
    *can_id = (uint32_t)id;
    return 1;
}
