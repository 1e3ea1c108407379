/* physics_port.c -- the stand-in robot's end of the SIL bridge's physics port, or its own physics.
 *
 * With the bridge (swarm-sim --firmware external): the twin senses and moves the robot.  After
 * every twin step the bridge sends SENSE (the tick, the twin's clock, pose, distances); the
 * firmware then sends its SensorFrame at once (frames on demand), as the bridge's Python
 * emulation does.  Whenever the firmware sets its wheels this end sends WHEELS.  The layout's
 * one home is sim_bridge/sil/fitl/physics_port.py (docs/firmware.md, "The physics port").
 *
 * With SENSE_RADIO the twin is also the radio: what the runtime broadcasts on the firmware link
 * (NeighbourStates, which the firmware ignores) goes to the bridge in RADIO messages, and what the
 * bridge's radio delivers to this robot comes back in RADIO messages, sent on to the runtime as
 * it is -- a robot's radio modem, played by the stand-in's HAL, not by the firmware library.
 *
 * Without it (a robot alone on a bench): nothing is within sensor range and the pose integrates
 * the wheel speeds (a differential drive), so a runtime driving it sees it move and stop.
 */
#define _DEFAULT_SOURCE /* sockets and multicast beside C99 */
#include <arpa/inet.h>
#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <unistd.h>

#include "standin.h"

#ifndef M_PI
#define M_PI 3.14159265358979323846
#endif

#define HELLO 1u
#define WHEELS 2u
#define SENSE 3u
#define RADIO 4u
#define HEADER_BYTES 8u
#define WHEELS_BYTES (HEADER_BYTES + 20u)
#define SENSE_BYTES (HEADER_BYTES + 20u + 4u + 32u)
#define WHEELS_RUNTIME_HEARD 1u
#define SENSE_POSE_VALID 1u
#define SENSE_ALIVE 2u
#define SENSE_LINK_CUT 4u
#define SENSE_EPISODE_OVER 8u
#define SENSE_RADIO 16u
#define HELLO_PERIOD_MS 1000u
#define KEEPALIVE_PERIOD_MS 1000u

static void header(uint8_t *p, uint8_t type, uint8_t robot_id)
{
    memcpy(p, "SWPP", 4);
    p[4] = 1u; /* version */
    p[5] = type;
    p[6] = robot_id;
    p[7] = 0u;
}

static void put_u32(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); p[2] = (uint8_t)(v >> 16); p[3] = (uint8_t)(v >> 24);
}

static uint32_t get_u32(const uint8_t *p)
{
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}

static void put_f32(uint8_t *p, float v)
{
    uint32_t bits;
    memcpy(&bits, &v, 4);
    put_u32(p, bits);
}

static float get_f32(const uint8_t *p)
{
    uint32_t bits = get_u32(p);
    float v;
    memcpy(&v, &bits, 4);
    return v;
}

int standin_physics_open(standin_physics_t *p, const char *address, char *error, size_t error_n)
{
    char host[64];
    const char *colon = address ? strrchr(address, ':') : NULL;
    unsigned k;
    memset(p, 0, sizeof *p);
    p->fd = -1;
    for (k = 0; k < SWARM_N_SENSORS; k++) {
        p->distances[k] = INFINITY;
    }
    p->pose_valid = true;
    p->moved_ms = standin_now_ms();
    if (address == NULL) {
        return 0; /* own physics */
    }
    if (colon == NULL || (size_t)(colon - address) >= sizeof host) {
        snprintf(error, error_n, "--physics %s: expected HOST:PORT", address);
        return -1;
    }
    memcpy(host, address, (size_t)(colon - address));
    host[colon - address] = 0;
    p->bridge.sin_family = AF_INET;
    p->bridge.sin_port = htons((uint16_t)atoi(colon + 1));
    if (inet_pton(AF_INET, host, &p->bridge.sin_addr) != 1 || p->bridge.sin_port == 0) {
        snprintf(error, error_n, "--physics %s: expected HOST:PORT (IPv4)", address);
        return -1;
    }
    p->fd = socket(AF_INET, SOCK_DGRAM, 0);
    if (p->fd < 0 || connect(p->fd, (struct sockaddr *)&p->bridge, sizeof p->bridge) != 0) {
        snprintf(error, error_n, "--physics %s: %s", address, strerror(errno));
        return -1;
    }
    p->pose_valid = false; /* until the twin says where the robot is */
    p->flags = SENSE_ALIVE;
    return 0;
}

bool standin_offline(const standin_t *s)
{
    const standin_physics_t *p = &s->physics;
    return p->fd >= 0 && p->heard && ((p->flags & SENSE_LINK_CUT) || !(p->flags & SENSE_ALIVE));
}

void standin_physics_wheels(standin_t *s)
{
    standin_physics_t *p = &s->physics;
    uint8_t msg[WHEELS_BYTES];
    float v = 0.0f, w = 0.0f;
    int8_t action = -1;
    uint32_t seq = 0;
    if (p->fd < 0) {
        return;
    }
    (void)swarm_fw_current_command(&s->fw, &v, &w, &action, &seq);
    header(msg, WHEELS, s->robot_id);
    put_f32(msg + 8, p->left_mps);
    put_f32(msg + 12, p->right_mps);
    msg[16] = swarm_fw_status(&s->fw);
    msg[17] = (uint8_t)action;
    msg[18] = swarm_fw_runtime_heard(&s->fw) ? WHEELS_RUNTIME_HEARD : 0u; /* flags (uint16 LE) */
    msg[19] = 0u;
    put_u32(msg + 20, seq);
    put_u32(msg + 24, swarm_fw_counters(&s->fw)->commands);
    (void)send(p->fd, msg, sizeof msg, 0); /* lost: the next one (at the latest the keep-alive) says it again */
    p->keepalive_due_ms = standin_now_ms() + KEEPALIVE_PERIOD_MS;
}

static void take_sense(standin_t *s, const uint8_t *msg)
{
    standin_physics_t *p = &s->physics;
    unsigned k;
    bool was_over = p->heard && (p->flags & SENSE_EPISODE_OVER);
    p->heard = true;
    p->tick = get_u32(msg + 8);
    p->pose.time_ms = get_u32(msg + 12);
    p->pose.x_m = get_f32(msg + 16);
    p->pose.y_m = get_f32(msg + 20);
    p->pose.yaw_rad = get_f32(msg + 24);
    p->flags = msg[28];
    p->pose_valid = (p->flags & SENSE_POSE_VALID) != 0;
    for (k = 0; k < SWARM_N_SENSORS; k++) {
        p->distances[k] = get_f32(msg + 32 + 4 * k);
    }
    if ((p->flags & SENSE_EPISODE_OVER) && !was_over) {
        swarm_fw_shutdown(&s->fw);
        standin_log(s, "shutdown", "\"reason\":\"episode over\"");
    }
    if (!standin_offline(s) && swarm_fw_status(&s->fw) != SWARM_STATUS_SHUTDOWN) {
        swarm_fw_sample_ready(&s->fw); /* the sensors of this tick: its frame now */
    }
}

void standin_physics_receive(standin_t *s)
{
    standin_physics_t *p = &s->physics;
    uint8_t msg[HEADER_BYTES + SWARM_MAVLINK_MAX_DATAGRAM_BYTES];
    ssize_t n;
    if (p->fd < 0) {
        return;
    }
    while ((n = recv(p->fd, msg, sizeof msg, MSG_DONTWAIT)) >= 0) {
        if ((size_t)n < HEADER_BYTES || memcmp(msg, "SWPP", 4) != 0 || msg[4] != 1u || msg[6] != s->robot_id) {
            continue; /* not for this robot */
        }
        if (msg[5] == SENSE && (size_t)n == SENSE_BYTES) {
            take_sense(s, msg);
        } else if (msg[5] == RADIO && !standin_offline(s) && s->link.kind != LINK_CAN_UDP) {
            (void)standin_link_send(s, msg + HEADER_BYTES, (size_t)n - HEADER_BYTES); /* relays, to the runtime */
        }
    }
}

void standin_physics_radio_out(standin_t *s, const uint8_t *datagram, size_t n)
{
    standin_physics_t *p = &s->physics;
    uint8_t msg[HEADER_BYTES + SWARM_MAVLINK_MAX_DATAGRAM_BYTES];
    if (p->fd < 0 || !(p->flags & SENSE_RADIO) || n > SWARM_MAVLINK_MAX_DATAGRAM_BYTES) {
        return;
    }
    header(msg, RADIO, s->robot_id);
    memcpy(msg + HEADER_BYTES, datagram, n);
    (void)send(p->fd, msg, HEADER_BYTES + n, 0);
}

void standin_physics_tick(standin_t *s)
{
    standin_physics_t *p = &s->physics;
    uint32_t now = standin_now_ms();
    if (p->fd >= 0) {
        if (!p->heard && swarm_fw_reached(now, p->hello_due_ms)) {
            uint8_t msg[HEADER_BYTES];
            header(msg, HELLO, s->robot_id);
            (void)send(p->fd, msg, sizeof msg, 0);
            p->hello_due_ms = now + HELLO_PERIOD_MS;
        }
        if (p->heard && swarm_fw_reached(now, p->keepalive_due_ms)) {
            standin_physics_wheels(s);
        }
        return;
    }
    /* own physics: a differential drive integrated between polls; the pose clock is the firmware's */
    {
        float dt = (float)(now - p->moved_ms) / 1000.0f;
        float v = (p->left_mps + p->right_mps) / 2.0f;
        float w = (p->right_mps - p->left_mps) / SWARM_AXLE_LENGTH_M;
        if (dt > 0.0f) {
            p->pose.x_m += v * cosf(p->pose.yaw_rad) * dt;
            p->pose.y_m += v * sinf(p->pose.yaw_rad) * dt;
            p->pose.yaw_rad = remainderf(p->pose.yaw_rad + w * dt, 2.0f * (float)M_PI); /* within +-pi */
        }
        p->moved_ms = now;
        p->pose.time_ms = now;
    }
}
