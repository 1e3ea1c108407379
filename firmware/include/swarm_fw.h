/* swarm_fw.h -- the reference firmware of the swarm protocol (docs/protocol.md), in C99.
 *
 * The firmware side of one robot's link, on MAVLink 2 (UDP datagrams or a serial byte stream)
 * or CAN (classic multi-frame or CAN FD), signed or not:
 *
 *   - a SensorFrame every tau = 0.2 s (seq + 1 each, the readings and the pose of the HAL),
 *   - each valid WheelCommand addressed to this robot applied at once (wheel speeds from v, w),
 *   - the 0.5 s wheel watchdog: no valid command for 0.5 s -> wheels stopped and
 *     STOPPED_BY_TIMEOUT in every frame and heartbeat until commands resume,
 *   - a Heartbeat (role FIRMWARE) every second,
 *   - MAVLink 2 signing (docs/protocol_mavlink.md section 7) or authenticated CAN
 *     (docs/protocol_can.md), with the replay and freshness rules of the Python reference,
 *   - the parse limits (datagrams over 1472 bytes dropped unread, 16 frames and 8 false
 *     starts per datagram), and every bad input counted, never acted on,
 *   - two runtimes heard for one robot id reported (and answered on a signed MAVLink link),
 *   - optional bring-up test commands (pause SensorFrames, reboot) for the HIL suite.
 *
 * Use: fill in swarm_hal.h for the board, then
 *
 *     static swarm_fw_t fw;
 *     swarm_fw_config_t cfg = swarm_fw_default_config(robot_id, SWARM_TRANSPORT_MAVLINK);
 *     cfg.swarm_key = key;                 // 32 bytes, or NULL for an unsigned link
 *     swarm_fw_init(&fw, &cfg);
 *     for (;;) {
 *         n = uart_read(buf, sizeof buf);   // whatever the board has
 *         if (n) swarm_fw_receive_bytes(&fw, buf, n);
 *         swarm_fw_poll(&fw);               // timers: frames, watchdog, heartbeats
 *     }
 *
 * No dynamic memory, no global state (several instances may live in one program); double
 * precision only where the protocol's rounding needs it (the 8 distances of a frame, CAN's
 * time_s), five times a second.  The state is this struct; treat its members as private and
 * read the counters with swarm_fw_counters().
 */
#ifndef SWARM_FW_H
#define SWARM_FW_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "swarm_generated.h"
#include "swarm_hal.h"

#ifdef __cplusplus
extern "C" {
#endif

/* SWARM_FW_VERSION: swarm_generated.h (pyproject.toml's version) */

typedef enum {
    SWARM_TRANSPORT_MAVLINK = 0, /* MAVLink 2 */
    SWARM_TRANSPORT_CAN = 1,     /* classic CAN: 8-byte frames, multi-frame transfers */
    SWARM_TRANSPORT_CAN_FD = 2   /* CAN FD: one frame per record */
} swarm_transport_t;

/* Bring-up test commands (MAVLink COMMAND_LONG to this robot, component 1, signed when signing
 * is on).  Obeyed only with swarm_fw_config_t.test_commands set (docs/firmware.md). */
#define SWARM_TEST_CMD_PAUSE_FRAMES 31010u /* MAV_CMD_USER_1: send no SensorFrame for param1 ms */
#define SWARM_TEST_CMD_REBOOT 246u         /* MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, param1 = 1: reboot */

typedef struct {
    uint8_t robot_id;            /* 1..250: the system id / CAN source of everything sent */
    swarm_transport_t transport;
    const uint8_t *swarm_key;    /* 32 bytes: sign (MAVLink) or authenticate (CAN) every frame and
                                    refuse unsigned ones; NULL: unsigned.  Kept by pointer. */
    uint8_t signing_link_id;     /* MAVLink signing link id of this link (0 unless several links) */
    uint64_t signing_timestamp_floor; /* MAVLink: the last signing timestamp before a reboot (NVM) */
    bool serial_stream;          /* MAVLink on a byte stream (serial): frames may span receives */
    bool frames_on_demand;       /* the port calls swarm_fw_sample_ready() instead of the 5 Hz timer */
    bool test_commands;          /* obey SWARM_TEST_CMD_* (bring-up and HIL runs only) */
    void *hal;                   /* handed to every swarm_hal_* function */
} swarm_fw_config_t;

/* What the firmware saw and did; each bad input is counted once, in one of them. */
typedef struct {
    uint32_t frames_sent;          /* SensorFrames */
    uint32_t heartbeats_sent;
    uint32_t send_errors;          /* the HAL refused a send */
    uint32_t commands;             /* valid WheelCommands applied */
    uint32_t heartbeats_heard;     /* Heartbeats delivered (any role) */
    uint32_t malformed;            /* bad CRC, junk, cut frames, bad fields, broken transfers */
    uint32_t rejected;             /* MAVLink 1, unsigned/forged/replayed/stale, for another robot */
    uint32_t ignored;              /* well-formed traffic that is no record for a firmware */
    uint32_t dropped;              /* sequence gaps: frames (MAVLink) or records (CAN) lost */
    uint32_t echoes;               /* own frames heard back */
    uint32_t oversize;             /* datagrams over the size limit, dropped unread (also malformed) */
    uint32_t over_budget;          /* datagrams cut at the frame or false-start budget (also malformed) */
    uint32_t watchdog_stops;       /* times the watchdog stopped the wheels */
    uint32_t duplicate_heartbeats; /* runtime heartbeats of a second live instance for this robot */
    uint32_t test_commands;        /* test commands obeyed */
    uint32_t frames_paused;        /* SensorFrames not sent while paused by a test command */
} swarm_fw_counters_t;

/* ---- internal state (sizes fixed at compile time; see docs/firmware.md "Memory") ---- */
#define SWARM_FW_INSTANCES 4        /* runtime instances watched for duplicates */
#define SWARM_FW_SENDERS 8          /* MAVLink senders whose header sequence is tracked */
#define SWARM_FW_REPLAY_STREAMS 16  /* MAVLink signing streams remembered */
#define SWARM_FW_STREAM_BUFFER 576  /* MAVLink serial: bytes held between receives (2 frames + a bit) */
#define SWARM_FW_CAN_TRANSFERS 16   /* CAN transfers reassembled at once, all streams together */
#define SWARM_FW_CAN_BROKEN 8       /* CAN streams whose damage is remembered as counted */
#define SWARM_FW_CAN_RX_STREAMS 4   /* CAN (type, source) streams whose link sequence is tracked */
#define SWARM_FW_CAN_MAX_BODY 24    /* the largest body a firmware receives (authenticated command) */

typedef struct {
    uint32_t instance;
    uint32_t last_heard_ms;
    uint32_t seq;      /* its latest Heartbeat, to answer a duplicate with */
    uint8_t status;
    bool used;
} swarm_fw_instance_t;

typedef struct {
    uint8_t sysid, compid, expected;
    bool used;
    uint32_t last_ms;
} swarm_fw_sender_t;

typedef struct {
    uint8_t sysid, compid, link_id;
    bool used;
    uint64_t timestamp;
    uint32_t touched; /* for replacing the least recently updated stream when full */
} swarm_fw_replay_t;

typedef struct {
    bool used;
    uint32_t key;           /* type << 24 | source << 16 | dest << 8 | authenticated */
    uint8_t next_index;
    uint8_t have;           /* body bytes so far */
    bool counted;           /* its loss is already counted */
    uint32_t started_ms;
    uint32_t serial;        /* start order: the oldest goes first */
    uint8_t body[SWARM_FW_CAN_MAX_BODY];
} swarm_fw_can_partial_t;

typedef struct {
    bool used;
    uint32_t key;           /* a stream whose damage is counted: its stray frames are dropped quietly */
    uint32_t since_ms;
    uint32_t serial;        /* marking order: the oldest mark goes first when the table is full */
} swarm_fw_can_broken_t;

#define SWARM_FW_CAN_RECORD_BYTES 9 /* a received record's payload after its link sequence */

typedef struct {
    uint8_t type, source, last;
    bool used, have_last;
    uint8_t recent_n;           /* the last SWARM_CAN_STALE_WINDOW records accepted, oldest first */
    uint8_t recent_seq[SWARM_CAN_STALE_WINDOW];
    uint8_t recent_record[SWARM_CAN_STALE_WINDOW][SWARM_FW_CAN_RECORD_BYTES];
    int64_t last_freshness;     /* authenticated: the last freshness accepted */
    bool have_freshness;
    uint32_t touched;
} swarm_fw_can_stream_t;

typedef struct swarm_fw {
    swarm_fw_config_t cfg;
    uint32_t now_ms;
    uint32_t next_frame_ms;
    uint32_t next_heartbeat_ms;
    uint32_t frame_seq;        /* the next SensorFrame's seq */
    uint32_t heartbeat_seq;    /* the next Heartbeat's seq */
    uint8_t status;            /* SWARM_STATUS_* */
    bool have_command;
    bool wheels_moving;
    uint32_t last_command_ms;
    float linear_mps, angular_radps;
    int8_t action;
    uint32_t command_seq;
    bool paused;
    uint32_t paused_until_ms;
    bool reboot_requested;
    bool rx_from_peer;         /* the last receive held a verified frame of this robot's runtime */
    bool runtime_heard;        /* a verified frame of this robot's runtime arrived since the start */
    uint32_t current_instance;  /* the runtime instance heard last */
    swarm_fw_instance_t instances[SWARM_FW_INSTANCES];
    uint32_t duplicate_ids[SWARM_FW_INSTANCES]; /* instances ever part of a duplicate */
    uint8_t duplicate_next;
    swarm_fw_counters_t counters;
    /* MAVLink */
    uint8_t tx_seq;
    uint32_t heading_seq[SWARM_HEADINGS_KEPT]; /* yaw of the last frames sent, by seq: a world-frame */
    float heading_yaw[SWARM_HEADINGS_KEPT];    /* command is projected on the heading it answers */
    uint8_t heading_n, heading_next;
    uint64_t sign_last_timestamp;
    bool signed_any;           /* own stream noted (frames of it arriving elsewhere are replays) */
    uint32_t replay_clock;
    swarm_fw_sender_t senders[SWARM_FW_SENDERS];
    swarm_fw_replay_t replay[SWARM_FW_REPLAY_STREAMS];
    uint8_t stream_buf[SWARM_FW_STREAM_BUFFER];
    size_t stream_used;
    /* CAN */
    uint8_t can_key[32];       /* HMAC-SHA256(swarm key, "swarm-can-auth-v1") */
    uint8_t can_tx_seq[8];     /* link sequence per message type */
    uint64_t can_tx_freshness[8];
    uint32_t can_serial;       /* start order of transfers */
    uint32_t can_clock;        /* use order of keys and streams */
    swarm_fw_can_partial_t can_partials[SWARM_FW_CAN_TRANSFERS];
    swarm_fw_can_broken_t can_broken[SWARM_FW_CAN_BROKEN];
    swarm_fw_can_stream_t can_streams[SWARM_FW_CAN_RX_STREAMS];
} swarm_fw_t;

/* Wrap-safe: whether millisecond time `now` (swarm_hal_millis) has reached `t`. */
static inline bool swarm_fw_reached(uint32_t now, uint32_t t) { return (int32_t)(now - t) >= 0; }

/* A configuration with the defaults: unsigned, 5 Hz timer, no test commands. */
swarm_fw_config_t swarm_fw_default_config(uint8_t robot_id, swarm_transport_t transport);

/* Start the firmware: wheels stopped, first Heartbeat and SensorFrame at the next poll.
 * Returns 0, or -1 for a bad configuration (robot id outside 1..250, unknown transport). */
int swarm_fw_init(swarm_fw_t *fw, const swarm_fw_config_t *cfg);

/* Call often (every few milliseconds; at least every 10 ms keeps the watchdog within 10 ms):
 * the watchdog, SensorFrames on the 5 Hz timer, Heartbeats, test command timers. */
void swarm_fw_poll(swarm_fw_t *fw);

/* With frames_on_demand: the sensors were sampled; send the SensorFrame now. */
void swarm_fw_sample_ready(swarm_fw_t *fw);

/* Input.  A datagram (UDP: exactly what one recv returned), bytes of a serial stream, or one
 * CAN frame.  Everything is parsed, checked and counted; valid commands act at once. */
void swarm_fw_receive_datagram(swarm_fw_t *fw, const uint8_t *data, size_t n);
void swarm_fw_receive_bytes(swarm_fw_t *fw, const uint8_t *data, size_t n);
void swarm_fw_receive_can(swarm_fw_t *fw, uint32_t can_id, const uint8_t *data, uint8_t len, bool fd);

/* The port's own transport got bytes it could not make a frame of (e.g. an undecodable CAN
 * datagram on a UDP bridge): counted as malformed, like every bad input. */
void swarm_fw_count_malformed(swarm_fw_t *fw);

/* The millisecond time (swarm_hal_millis) at which swarm_fw_poll() next has something to do:
 * a frame, a heartbeat, the watchdog, the end of a pause.  A port may sleep until then (or
 * until input arrives). */
uint32_t swarm_fw_next_deadline_ms(const swarm_fw_t *fw);

/* The robot is going away for good (SIL: the episode is over): wheels stopped, status SHUTDOWN in
 * every later frame and heartbeat, commands no longer obeyed. */
void swarm_fw_shutdown(swarm_fw_t *fw);

/* Whether the last receive held a verified frame of this robot's runtime (system = robot id,
 * component 191): a UDP port learns (pins) its reply address only from such a datagram. */
bool swarm_fw_last_receive_from_runtime(const swarm_fw_t *fw);

/* Whether this robot's runtime was heard since the start (a verified frame of it arrived). */
bool swarm_fw_runtime_heard(const swarm_fw_t *fw);

/* State, for the port and its logs. */
const swarm_fw_counters_t *swarm_fw_counters(const swarm_fw_t *fw);
uint8_t swarm_fw_status(const swarm_fw_t *fw);           /* SWARM_STATUS_* */
uint32_t swarm_fw_frame_seq(const swarm_fw_t *fw);      /* the seq the next SensorFrame carries */
bool swarm_fw_reboot_requested(const swarm_fw_t *fw);   /* a reboot test command arrived */
uint64_t swarm_fw_signing_timestamp(const swarm_fw_t *fw); /* keep across reboots (NVM) */
/* The command the wheels follow (false: none yet, or stopped by the watchdog). */
bool swarm_fw_current_command(const swarm_fw_t *fw, float *linear_mps, float *angular_radps, int8_t *action,
                              uint32_t *seq);

#ifdef __cplusplus
}
#endif

#endif /* SWARM_FW_H */
