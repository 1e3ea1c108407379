/* swarm_hal.h -- what a port of the reference firmware fills in: eight small functions.
 *
 * The library (swarm_fw.h) is the protocol; these functions are the robot.  Porting to an
 * e-puck2 (STM32F407, Cortex-M4F) or any other microcontroller is writing them for the board
 * (docs/firmware.md, "Porting"; firmware/ports/ has a skeleton for the e-puck2 and the
 * Linux stand-in robot of firmware/linux/ is a complete port).
 *
 * Every function gets the `hal` pointer of the firmware's configuration (swarm_fw_config_t),
 * so one program can run several firmware instances (tests, the fuzzer) and a board port can
 * ignore it.  None of them may block for long: the library calls them from swarm_fw_poll().
 *
 * Input is pushed, not pulled: when bytes or CAN frames arrive (UART or DMA interrupt,
 * socket, CAN FIFO), hand them to swarm_fw_receive_datagram(), swarm_fw_receive_bytes() or
 * swarm_fw_receive_can() from the main loop (not from the interrupt itself: they may send).
 */
#ifndef SWARM_HAL_H
#define SWARM_HAL_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "swarm_generated.h"

/* A pose in the shared world frame (x forward, y left, yaw counter-clockwise), and the time of
 * the pose source's clock when it was measured (shared by every robot: a tracking system's
 * clock, or the twin's tick clock in SIL).  SensorFrames carry this time. */
typedef struct {
    float x_m;
    float y_m;
    float yaw_rad;
    uint32_t time_ms;
} swarm_pose_t;

/* Milliseconds since boot, monotonic (wraps after 49.7 days; the library handles the wrap). */
uint32_t swarm_hal_millis(void *hal);

/* Wall-clock time in milliseconds since 1970-01-01 UTC, or 0 when the robot does not know the
 * time yet.  Only signing needs it (MAVLink signing timestamps, CAN freshness): keep it within
 * well under a second of the other robots (NTP on the companion computer, or set it from the
 * tracking system). */
uint64_t swarm_hal_unix_ms(void *hal);

/* The eight IR distances ps0..ps7 (ps0 front-right, numbering clockwise), metres from the body
 * surface along each ray; INFINITY (or anything > 0.5 m) when nothing is within range. */
void swarm_hal_read_distances(void *hal, float distances_m[SWARM_N_SENSORS]);

/* The robot's pose; false when there is no pose estimate (the frame then says so). */
bool swarm_hal_read_pose(void *hal, swarm_pose_t *pose);

/* Drive the wheels: left and right wheel surface speeds in m/s (0, 0 = stopped). */
void swarm_hal_set_wheels(void *hal, float left_mps, float right_mps);

/* MAVLink: send bytes, one whole datagram (UDP) or a run of bytes on a serial line.  False when
 * the transport refused them (counted; the watchdog covers what never arrives). */
bool swarm_hal_send(void *hal, const uint8_t *bytes, size_t n);

/* CAN: send one frame with a 29-bit extended identifier; `fd`: a CAN FD frame (len up to 64). */
bool swarm_hal_can_send(void *hal, uint32_t can_id, const uint8_t *data, uint8_t len, bool fd);

/* Restart the firmware (the bring-up test command "reboot", when enabled).  A microcontroller
 * resets (e.g. NVIC_SystemReset()); keep swarm_fw_signing_timestamp() in non-volatile memory
 * first and give it back as swarm_fw_config_t.signing_timestamp_floor after the restart. */
void swarm_hal_reboot(void *hal);

#endif /* SWARM_HAL_H */
