/* fw_internal.h -- what the firmware core (fw_core.c) and its transports (fw_mavlink.c, fw_can.c) share. */
#ifndef SWARM_FW_INTERNAL_H
#define SWARM_FW_INTERNAL_H

#include "swarm_fw.h"

/* One SensorFrame, as the core sampled it, before a transport encodes it. */
typedef struct {
    uint32_t seq;
    uint32_t time_ms;                    /* the pose source's clock (the firmware's when no pose) */
    uint16_t counts[SWARM_N_SENSORS];    /* readings in contract quanta (1 cm); SWARM_CAN_NOTHING_SEEN = none */
    float x_m, y_m, yaw_rad;
    bool pose_valid;
    uint8_t status;
} swarm_fw_frame_t;

/* One Heartbeat to send (the firmware's own, or a duplicate's answer). */
typedef struct {
    uint32_t seq;
    uint8_t role;    /* SWARM_ROLE_* */
    uint8_t status;  /* SWARM_STATUS_* */
    uint32_t instance;
} swarm_fw_heartbeat_t;

/* A transport: how records leave, and its state's start. */
typedef struct {
    void (*start)(swarm_fw_t *fw);
    void (*send_frame)(swarm_fw_t *fw, const swarm_fw_frame_t *frame);
    void (*send_heartbeat)(swarm_fw_t *fw, const swarm_fw_heartbeat_t *heartbeat);
} swarm_fw_transport_t;

extern const swarm_fw_transport_t swarm_fw_mavlink_transport;
extern const swarm_fw_transport_t swarm_fw_can_transport;

/* ---- what a transport hands the core once a record decoded and verified ---- */
/* A valid WheelCommand for this robot: the wheels follow it at once, the watchdog restarts. */
void swarm_fw_take_command(swarm_fw_t *fw, float linear_mps, float angular_radps, int8_t action, uint32_t seq);
/* A runtime Heartbeat for this robot; returns true with `answer` filled when it is a second live
 * instance's and the transport should answer it (see fw_core.c). */
bool swarm_fw_take_runtime_heartbeat(swarm_fw_t *fw, uint32_t seq, uint8_t status, uint32_t instance,
                                     swarm_fw_heartbeat_t *answer);
/* A test command (SWARM_TEST_CMD_*) addressed to this robot; false when not obeyed. */
bool swarm_fw_take_test_command(swarm_fw_t *fw, uint32_t command, float param1);

/* Whether a record's number is finite and within +-limit (the Python record checks). */
bool swarm_fw_finite_within(double value, double limit);


static inline void swarm_fw_put_u16(uint8_t *p, uint16_t v) { p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); }
static inline void swarm_fw_put_u32(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); p[2] = (uint8_t)(v >> 16); p[3] = (uint8_t)(v >> 24);
}
static inline void swarm_fw_put_u64(uint8_t *p, uint64_t v)
{
    swarm_fw_put_u32(p, (uint32_t)v);
    swarm_fw_put_u32(p + 4, (uint32_t)(v >> 32));
}
static inline uint16_t swarm_fw_get_u16(const uint8_t *p) { return (uint16_t)(p[0] | (p[1] << 8)); }
static inline uint32_t swarm_fw_get_u32(const uint8_t *p)
{
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}
static inline uint64_t swarm_fw_get_u48(const uint8_t *p)
{
    return (uint64_t)swarm_fw_get_u32(p) | ((uint64_t)swarm_fw_get_u16(p + 4) << 32);
}

#endif /* SWARM_FW_INTERNAL_H */
