/* standin.h -- the Linux stand-in robot: the reference firmware on a PC, for SIL and CI.
 *
 * One process is one robot: the firmware library (swarm_fw.h) with a HAL made of sockets.  Its
 * link is a MAVLink UDP port (udpin: it listens, as a robot's radio would; or udpout) or a CAN bus
 * in python-can's udp_multicast wire format; its physics is either the SIL bridge's (the physics
 * port: the twin senses and moves the robot) or its own (a robot alone on a bench: the pose
 * integrates the wheel speeds, nothing is within sensor range).  See docs/firmware.md.
 */
#ifndef SWARM_STANDIN_H
#define SWARM_STANDIN_H

#include <netinet/in.h>
#include <stdbool.h>
#include <stdint.h>
#include <stdio.h>

#include "swarm_fw.h"

typedef enum { LINK_MAVLINK_UDPIN, LINK_MAVLINK_UDPOUT, LINK_CAN_UDP } standin_link_kind_t;

/* A robot's link: the socket, and for udpin the pinned peer (docs/protocol_mavlink.md section 3). */
typedef struct {
    standin_link_kind_t kind;
    int fd;
    struct sockaddr_in address;   /* udpin: where it listens; udpout: the peer; CAN: an IPv4 group */
    struct sockaddr_in6 group6;   /* CAN on an IPv6 group (the SIL default, interface-local ff11::) */
    bool v6;                      /* CAN: the group is group6 */
    bool pinned;
    struct sockaddr_in peer;      /* udpin: where replies go */
    uint32_t peer_heard_ms;       /* the pinned peer's last frame fit to pin */
    bool can_fd;                  /* CAN: send FD frames (and read them) */
    uint32_t undecodable;         /* CAN: datagrams that were no CAN frame */
} standin_link_t;

/* The bridge's physics port, or the robot's own physics. */
typedef struct {
    int fd;                      /* -1: own physics */
    struct sockaddr_in bridge;
    bool heard;                  /* a SENSE arrived */
    uint32_t hello_due_ms;
    uint32_t keepalive_due_ms;
    uint32_t tick;
    uint8_t flags;               /* of the last SENSE */
    float distances[SWARM_N_SENSORS];
    swarm_pose_t pose;
    bool pose_valid;
    float left_mps, right_mps;   /* what the wheels were set to */
    uint32_t moved_ms;           /* own physics: when the pose was last integrated */
} standin_physics_t;

typedef struct {
    uint8_t robot_id;
    swarm_fw_t fw;
    swarm_fw_config_t cfg;
    uint8_t key[32];
    standin_link_t link;
    standin_physics_t physics;
    FILE *log;
    bool reboot;                 /* the HAL was asked to reboot */
    bool quiet;
} standin_t;

/* standin_links.c */
int standin_link_open(standin_link_t *link, const char *address, char *error, size_t error_n);
void standin_link_receive(standin_t *s);   /* everything waiting on the link into the firmware */
bool standin_link_send(standin_t *s, const uint8_t *bytes, size_t n);
bool standin_link_can_send(standin_t *s, uint32_t can_id, const uint8_t *data, uint8_t len, bool fd);

/* physics_port.c */
int standin_physics_open(standin_physics_t *p, const char *address, char *error, size_t error_n);
void standin_physics_receive(standin_t *s); /* SENSE messages: new sensing, a frame each tick */
void standin_physics_tick(standin_t *s);    /* HELLO until heard, WHEELS keep-alive, own physics */
void standin_physics_wheels(standin_t *s);  /* tell the bridge what the wheels were set to */
/* SIL radio: hand the bridge a datagram of the runtime's that held traffic for its neighbours */
void standin_physics_radio_out(standin_t *s, const uint8_t *datagram, size_t n);
/* Whether the robot's link carries nothing: its twin robot failed, or the bridge cut the link. */
bool standin_offline(const standin_t *s);

/* can_udp.c: python-can's udp_multicast wire format (one msgpack map per datagram) */
size_t can_udp_pack(uint8_t *out, size_t cap, uint32_t can_id, const uint8_t *data, uint8_t len, bool fd,
                    double timestamp);
/* 1: a CAN frame (extended data frame: id, data, len, fd); 0: a frame of no interest (standard id,
 * remote or error frame); -1: not a CAN frame in that format */
int can_udp_unpack(const uint8_t *in, size_t n, uint32_t *can_id, uint8_t *data, uint8_t *len, bool *fd);

/* standin.c */
uint32_t standin_now_ms(void);
double standin_monotonic_s(void);
void standin_log(standin_t *s, const char *event, const char *fields_json);

#endif /* SWARM_STANDIN_H */
