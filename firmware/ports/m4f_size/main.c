/* main.c -- the smallest program around the library, for its Cortex-M4F size (make m4f-size).
 *
 * The HAL functions touch memory-mapped registers of an imaginary board (volatile stores and
 * loads, so nothing is optimised away); main() runs the firmware loop.  Linked with
 * --gc-sections, the image holds what a robot's flash would hold of the library, plus these
 * few bytes, newlib-nano's memcpy/memset and the soft-double routines the library's 5 Hz
 * double arithmetic needs.  Not a port: see ports/epuck2/ for one.
 */
#include "swarm_fw.h"

#define REG(addr) (*(volatile uint32_t *)(addr))

uint32_t swarm_hal_millis(void *hal)
{
    (void)hal;
    return REG(0x40000000u);
}

uint64_t swarm_hal_unix_ms(void *hal)
{
    (void)hal;
    return ((uint64_t)REG(0x40000008u) << 32) | REG(0x40000004u);
}

void swarm_hal_read_distances(void *hal, float distances_m[SWARM_N_SENSORS])
{
    unsigned k;
    (void)hal;
    for (k = 0; k < SWARM_N_SENSORS; k++) {
        distances_m[k] = (float)REG(0x40001000u + 4u * k) * 0.001f;
    }
}

bool swarm_hal_read_pose(void *hal, swarm_pose_t *pose)
{
    (void)hal;
    pose->x_m = (float)(int32_t)REG(0x40002000u) * 0.001f;
    pose->y_m = (float)(int32_t)REG(0x40002004u) * 0.001f;
    pose->yaw_rad = (float)(int32_t)REG(0x40002008u) * 0.001f;
    pose->time_ms = REG(0x4000200Cu);
    return REG(0x40002010u) != 0;
}

void swarm_hal_set_wheels(void *hal, float left_mps, float right_mps)
{
    (void)hal;
    REG(0x40003000u) = (uint32_t)(int32_t)(left_mps * 1000.0f);
    REG(0x40003004u) = (uint32_t)(int32_t)(right_mps * 1000.0f);
}

bool swarm_hal_send(void *hal, const uint8_t *bytes, size_t n)
{
    size_t k;
    (void)hal;
    for (k = 0; k < n; k++) {
        REG(0x40004000u) = bytes[k];
    }
    return true;
}

bool swarm_hal_can_send(void *hal, uint32_t can_id, const uint8_t *data, uint8_t len, bool fd)
{
    uint8_t k;
    (void)hal;
    REG(0x40005000u) = can_id | (fd ? 0x80000000u : 0u);
    for (k = 0; k < len; k++) {
        REG(0x40005004u) = data[k];
    }
    return true;
}

void swarm_hal_reboot(void *hal) { (void)hal; REG(0xE000ED0Cu) = 0x05FA0004u; /* SCB AIRCR SYSRESETREQ */ }

int main(void)
{
    static swarm_fw_t fw;
#ifndef SWARM_FW_NO_MAVLINK
    static uint8_t rx[SWARM_MAVLINK_MAX_DATAGRAM_BYTES];
#endif
    swarm_fw_config_t cfg;
#ifdef SWARM_FW_NO_MAVLINK
    cfg = swarm_fw_default_config(1, SWARM_TRANSPORT_CAN);
#else
    cfg = swarm_fw_default_config(1, SWARM_TRANSPORT_MAVLINK);
#endif
    cfg.swarm_key = (const uint8_t *)0x08070000u; /* the key in a flash page of its own */
    swarm_fw_init(&fw, &cfg);
    for (;;) {
        uint32_t n = REG(0x40006000u);
#ifndef SWARM_FW_NO_MAVLINK
        if (n > 0 && n <= sizeof rx) {
            uint32_t k;
            for (k = 0; k < n; k++) {
                rx[k] = (uint8_t)REG(0x40006004u);
            }
            swarm_fw_receive_bytes(&fw, rx, n);
        }
#endif
#ifndef SWARM_FW_NO_CAN
        if (n == 0 && REG(0x40007000u)) {
            uint8_t data[64];
            uint32_t id = REG(0x40007004u), len = REG(0x40007008u) & 63u, k;
            for (k = 0; k < len; k++) {
                data[k] = (uint8_t)REG(0x4000700Cu);
            }
            swarm_fw_receive_can(&fw, id, data, (uint8_t)len, (id >> 31) != 0);
        }
#endif
        swarm_fw_poll(&fw);
    }
}
