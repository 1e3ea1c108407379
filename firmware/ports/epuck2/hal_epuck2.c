/* hal_epuck2.c -- a skeleton port of the reference firmware to the e-puck2 (STM32F407, Cortex-M4F).
 *
 * Porting is filling in the eight functions of swarm_hal.h.  This file does it in terms of the
 * board's own facilities, declared below as board_* functions: map each to your board support
 * (on the e-puck2, the main processor's library: proximity sensors, stepper motors, a UART or the
 * ESP32 radio module, a millisecond tick).  Everything protocol-side is the library's.
 *
 * The runtime (swarm-runtime on a companion computer, e.g. a Raspberry Pi on an extension board)
 * reaches the firmware on a serial line (MAVLink byte stream: serial_stream = true) or through
 * the ESP32 as UDP datagrams (serial_stream = false, one datagram per board_link_read).
 * docs/firmware.md ("Porting to an e-puck2") walks through each function and the bring-up.
 *
 * Compiled (not linked) by `make m4f-size`, so it keeps building as the library changes.
 */
#include <math.h>
#include <string.h>

#include "swarm_fw.h"

/* ---- what the board provides (replace with your board support) ---------------------------------- */
extern uint32_t board_millis(void);                        /* SysTick milliseconds since reset */
extern uint64_t board_unix_ms(void);                       /* wall clock from the companion (0: not set) */
extern int board_proximity_raw(unsigned sensor);           /* IR reflection of ps0..ps7, ambient subtracted */
extern void board_motor_steps_per_s(int left, int right);  /* stepper speeds, +-1100 steps/s */
extern int32_t board_motor_steps(int side);                /* step counters, for odometry (0 left, 1 right) */
extern size_t board_link_write(const uint8_t *bytes, size_t n);
extern size_t board_link_read(uint8_t *bytes, size_t cap);  /* what arrived since the last call */
extern void board_reset(void);                             /* e.g. NVIC_SystemReset() */
extern bool board_tracker_pose(float *x_m, float *y_m, float *yaw_rad, uint32_t *time_ms); /* external tracking */
extern const uint8_t *board_swarm_key(void);               /* the key in a flash page of its own, or NULL */
extern void board_nvm_store_u64(uint64_t value);           /* the signing timestamp across a reset */
extern uint64_t board_nvm_load_u64(void);

/* e-puck2 geometry: 1000 steps per wheel turn, wheel diameter 41 mm (the contract's) */
#define WHEEL_CIRCUMFERENCE_M (3.14159265f * 0.041f)
#define STEPS_PER_TURN 1000.0f
#define MAX_STEPS_PER_S 1100

/* A reflection value -> distance from the body surface.  Calibrate per robot: the e-puck's IR
 * sensors read roughly proportional to 1/d^2 near the body and fade into noise beyond a few cm.
 * This curve is a placeholder: measure yours (docs/firmware.md, "Calibrating the sensors"). */
static float distance_of(int raw)
{
    const float at_1cm = 3000.0f, noise = 40.0f;
    if (raw <= noise) {
        return INFINITY; /* nothing within range */
    }
    return 0.01f * sqrtf(at_1cm / (float)raw);
}

uint32_t swarm_hal_millis(void *hal)
{
    (void)hal;
    return board_millis();
}

uint64_t swarm_hal_unix_ms(void *hal)
{
    (void)hal;
    return board_unix_ms();
}

void swarm_hal_read_distances(void *hal, float distances_m[SWARM_N_SENSORS])
{
    unsigned k;
    (void)hal;
    for (k = 0; k < SWARM_N_SENSORS; k++) {
        distances_m[k] = distance_of(board_proximity_raw(k)); /* ps0 front-right, clockwise */
    }
}

bool swarm_hal_read_pose(void *hal, swarm_pose_t *pose)
{
    /* the shared world frame needs an external reference (a camera tracker broadcasting poses);
     * odometry alone drifts and is not shared between robots */
    (void)hal;
    return board_tracker_pose(&pose->x_m, &pose->y_m, &pose->yaw_rad, &pose->time_ms);
}

void swarm_hal_set_wheels(void *hal, float left_mps, float right_mps)
{
    float per_step = WHEEL_CIRCUMFERENCE_M / STEPS_PER_TURN;
    int left = (int)lrintf(left_mps / per_step), right = (int)lrintf(right_mps / per_step);
    (void)hal;
    left = left > MAX_STEPS_PER_S ? MAX_STEPS_PER_S : left < -MAX_STEPS_PER_S ? -MAX_STEPS_PER_S : left;
    right = right > MAX_STEPS_PER_S ? MAX_STEPS_PER_S : right < -MAX_STEPS_PER_S ? -MAX_STEPS_PER_S : right;
    board_motor_steps_per_s(left, right);
}

bool swarm_hal_send(void *hal, const uint8_t *bytes, size_t n)
{
    (void)hal;
    return board_link_write(bytes, n) == n;
}

bool swarm_hal_can_send(void *hal, uint32_t can_id, const uint8_t *data, uint8_t len, bool fd)
{
    (void)hal; (void)can_id; (void)data; (void)len; (void)fd;
    return false; /* the e-puck2 has no CAN controller: its link is MAVLink */
}

void swarm_hal_reboot(void *hal)
{
    (void)hal;
    board_reset();
}

/* The main loop a port runs (call it from main() after the board is up). */
void epuck2_firmware_main(uint8_t robot_id);

void epuck2_firmware_main(uint8_t robot_id)
{
    static swarm_fw_t fw;
    static uint8_t rx[256];
    swarm_fw_config_t cfg = swarm_fw_default_config(robot_id, SWARM_TRANSPORT_MAVLINK);
    uint32_t saved_at = 0;
    cfg.swarm_key = board_swarm_key();
    cfg.serial_stream = true;                         /* a UART to the companion computer */
    cfg.signing_timestamp_floor = board_nvm_load_u64();
    swarm_fw_init(&fw, &cfg);
    for (;;) {
        size_t n = board_link_read(rx, sizeof rx);
        if (n > 0) {
            swarm_fw_receive_bytes(&fw, rx, n);
        }
        swarm_fw_poll(&fw);
        if (cfg.swarm_key != NULL && board_millis() - saved_at > 10000u) {
            /* every 10 s, 20 s ahead: after a reset the timestamps start beyond any sent before it
             * (and within the receivers' 60 s of future), even before the wall clock is known */
            board_nvm_store_u64(swarm_fw_signing_timestamp(&fw) + 20u * SWARM_SIGNING_UNITS_PER_S);
            saved_at = board_millis();
        }
    }
}
