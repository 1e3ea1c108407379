/* standin_links.c -- the stand-in robot's link: MAVLink over UDP, or CAN over python-can's udp_multicast.
 *
 * MAVLink udpin (what a robot's radio does): listen on HOST:PORT; replies go to the pinned peer,
 * learned only from a datagram holding a verified frame of this robot's runtime, and moved to
 * another address only after the pinned one sent no such frame for
 * SWARM_MAVLINK_PEER_REPIN_SILENCE_MS (docs/protocol_mavlink.md section 3).  udpout: a connected
 * socket to HOST:PORT.  CAN: join GROUP:PORT or [IPV6-GROUP]:PORT (one bus per robot in the SIL
 * layout, whose default group is IPv6 interface-local: it never leaves the host); every frame on
 * it is read, the firmware's acceptance rules pick.
 */
#define _DEFAULT_SOURCE /* sockets and multicast beside C99 */
#include <arpa/inet.h>
#include <errno.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <unistd.h>

#include "standin.h"

#define RECEIVE_BUFFER (SWARM_MAVLINK_MAX_DATAGRAM_BYTES + 1) /* one byte more: an oversize datagram shows */

static int parse_host_port(const char *text, struct sockaddr_in *addr)
{
    char host[64];
    const char *colon = strrchr(text, ':');
    long port;
    char *end;
    if (colon == NULL || (size_t)(colon - text) >= sizeof host) {
        return -1;
    }
    memcpy(host, text, (size_t)(colon - text));
    host[colon - text] = 0;
    port = strtol(colon + 1, &end, 10);
    if (*end != 0 || port < 1 || port > 65535) {
        return -1;
    }
    memset(addr, 0, sizeof *addr);
    addr->sin_family = AF_INET;
    addr->sin_port = htons((uint16_t)port);
    return inet_pton(AF_INET, host, &addr->sin_addr) == 1 ? 0 : -1;
}

static void share_port(int fd)
{
    int one = 1;
    setsockopt(fd, SOL_SOCKET, SO_REUSEADDR, &one, sizeof one);
#ifdef SO_REUSEPORT
    setsockopt(fd, SOL_SOCKET, SO_REUSEPORT, &one, sizeof one);
#endif
}

/* can:udp_multicast:[GROUP]:PORT -- as python-can joins an IPv6 group: port shared, bound on
 * every interface, the kernel's interface, loopback on, hop limit 1 */
static int open_can_v6(standin_link_t *link, const char *address, char *error, size_t error_n)
{
    const char *open = address + 18, *close_ = strchr(open, ']');
    char host[INET6_ADDRSTRLEN];
    struct ipv6_mreq group;
    struct sockaddr_in6 any;
    int hops = 1, loop = 1;
    long port;
    char *end;
    if (close_ == NULL || close_[1] != ':' || (size_t)(close_ - open - 1) >= sizeof host) {
        snprintf(error, error_n, "%s: expected can:udp_multicast:[IPV6-GROUP]:PORT", address);
        return -1;
    }
    memcpy(host, open + 1, (size_t)(close_ - open - 1));
    host[close_ - open - 1] = 0;
    port = strtol(close_ + 2, &end, 10);
    memset(&link->group6, 0, sizeof link->group6);
    link->group6.sin6_family = AF_INET6;
    if (*end != 0 || port < 1 || port > 65535 || inet_pton(AF_INET6, host, &link->group6.sin6_addr) != 1) {
        snprintf(error, error_n, "%s: expected can:udp_multicast:[IPV6-GROUP]:PORT", address);
        return -1;
    }
    link->group6.sin6_port = htons((uint16_t)port);
    link->kind = LINK_CAN_UDP;
    link->v6 = true;
    link->fd = socket(AF_INET6, SOCK_DGRAM, 0);
    if (link->fd < 0) {
        snprintf(error, error_n, "%s: socket: %s", address, strerror(errno));
        return -1;
    }
    share_port(link->fd);
    memset(&any, 0, sizeof any);
    any.sin6_family = AF_INET6;
    any.sin6_port = link->group6.sin6_port;
    any.sin6_addr = in6addr_any;
    group.ipv6mr_multiaddr = link->group6.sin6_addr;
    group.ipv6mr_interface = 0;
    if (bind(link->fd, (struct sockaddr *)&any, sizeof any) != 0 ||
        setsockopt(link->fd, IPPROTO_IPV6, IPV6_JOIN_GROUP, &group, sizeof group) != 0 ||
        setsockopt(link->fd, IPPROTO_IPV6, IPV6_MULTICAST_HOPS, &hops, sizeof hops) != 0 ||
        setsockopt(link->fd, IPPROTO_IPV6, IPV6_MULTICAST_LOOP, &loop, sizeof loop) != 0) {
        snprintf(error, error_n, "%s: cannot join the group: %s", address, strerror(errno));
        close(link->fd);
        link->fd = -1;
        return -1;
    }
    return 0;
}

int standin_link_open(standin_link_t *link, const char *address, char *error, size_t error_n)
{
    memset(link, 0, sizeof *link);
    link->fd = -1;
    if (strncmp(address, "mavlink:udpin:", 14) == 0 || strncmp(address, "mavlink:udpout:", 15) == 0) {
        bool in = strncmp(address, "mavlink:udpin:", 14) == 0;
        if (parse_host_port(address + (in ? 14 : 15), &link->address) != 0) {
            snprintf(error, error_n, "%s: expected mavlink:udpin:HOST:PORT or mavlink:udpout:HOST:PORT", address);
            return -1;
        }
        link->kind = in ? LINK_MAVLINK_UDPIN : LINK_MAVLINK_UDPOUT;
        link->fd = socket(AF_INET, SOCK_DGRAM, 0);
        if (link->fd < 0) {
            snprintf(error, error_n, "%s: socket: %s", address, strerror(errno));
            return -1;
        }
        if (in ? bind(link->fd, (struct sockaddr *)&link->address, sizeof link->address)
               : connect(link->fd, (struct sockaddr *)&link->address, sizeof link->address)) {
            snprintf(error, error_n, "%s: %s", address,
                     errno == EADDRINUSE ? "the port is already in use" : strerror(errno));
            close(link->fd);
            link->fd = -1;
            return -1;
        }
        return 0;
    }
    if (strncmp(address, "can:udp_multicast:", 18) == 0) {
        if (address[18] == '[') {
            return open_can_v6(link, address, error, error_n);
        }
        struct ip_mreq group;
        struct sockaddr_in any;
        unsigned char ttl = 1, loop = 1;
        if (parse_host_port(address + 18, &link->address) != 0) {
            snprintf(error, error_n, "%s: expected can:udp_multicast:GROUP:PORT or [IPV6-GROUP]:PORT", address);
            return -1;
        }
        link->kind = LINK_CAN_UDP;
        link->fd = socket(AF_INET, SOCK_DGRAM, 0);
        if (link->fd < 0) {
            snprintf(error, error_n, "%s: socket: %s", address, strerror(errno));
            return -1;
        }
        /* as python-can does: the port shared, bound on every interface, loopback on, TTL 1 */
        share_port(link->fd);
        memset(&any, 0, sizeof any);
        any.sin_family = AF_INET;
        any.sin_port = link->address.sin_port;
        any.sin_addr.s_addr = htonl(INADDR_ANY);
        group.imr_multiaddr = link->address.sin_addr;
        group.imr_interface.s_addr = htonl(INADDR_ANY);
        if (bind(link->fd, (struct sockaddr *)&any, sizeof any) != 0 ||
            setsockopt(link->fd, IPPROTO_IP, IP_ADD_MEMBERSHIP, &group, sizeof group) != 0 ||
            setsockopt(link->fd, IPPROTO_IP, IP_MULTICAST_TTL, &ttl, sizeof ttl) != 0 ||
            setsockopt(link->fd, IPPROTO_IP, IP_MULTICAST_LOOP, &loop, sizeof loop) != 0) {
            snprintf(error, error_n, "%s: cannot join the group: %s", address, strerror(errno));
            close(link->fd);
            link->fd = -1;
            return -1;
        }
        return 0;
    }
    snprintf(error, error_n, "%s: unknown link; valid: mavlink:udpin:HOST:PORT, mavlink:udpout:HOST:PORT, "
             "can:udp_multicast:GROUP:PORT", address);
    return -1;
}

static bool same_address(const struct sockaddr_in *a, const struct sockaddr_in *b)
{
    return a->sin_addr.s_addr == b->sin_addr.s_addr && a->sin_port == b->sin_port;
}

static void pin(standin_t *s, const struct sockaddr_in *from)
{
    standin_link_t *link = &s->link;
    uint32_t now = standin_now_ms();
    char fields[96];
    if (link->pinned && same_address(&link->peer, from)) {
        link->peer_heard_ms = now;
        return;
    }
    if (link->pinned && now - link->peer_heard_ms <= SWARM_MAVLINK_PEER_REPIN_SILENCE_MS) {
        return; /* the pinned runtime still talks: another address does not take its place */
    }
    link->pinned = true;
    link->peer = *from;
    link->peer_heard_ms = now;
    snprintf(fields, sizeof fields, "\"peer\":\"%s:%u\"", inet_ntoa(from->sin_addr), (unsigned)ntohs(from->sin_port));
    standin_log(s, "pinned", fields);
}

void standin_link_receive(standin_t *s)
{
    standin_link_t *link = &s->link;
    uint8_t buf[RECEIVE_BUFFER > 4096 ? RECEIVE_BUFFER : 4096];
    for (;;) {
        struct sockaddr_in from;
        socklen_t from_n = sizeof from;
        ssize_t n = recvfrom(link->fd, buf, sizeof buf, MSG_DONTWAIT, (struct sockaddr *)&from, &from_n);
        if (n < 0) {
            return; /* nothing more (or an ICMP error of a peer gone: nothing to read) */
        }
        if (standin_offline(s)) {
            continue; /* fault injection, or a failed robot: nothing arrives */
        }
        if (link->kind == LINK_CAN_UDP) {
            uint32_t id;
            uint8_t data[SWARM_CAN_FD_PAYLOAD_BYTES];
            uint8_t len;
            bool fd;
            int got = can_udp_unpack(buf, (size_t)n, &id, data, &len, &fd);
            if (got < 0) {
                link->undecodable++;
                swarm_fw_count_malformed(&s->fw);
            } else if (got > 0 && (!fd || link->can_fd)) { /* a classic bus drops FD frames, as python-can does */
                swarm_fw_receive_can(&s->fw, id, data, len, fd);
            }
            continue;
        }
        {
            uint32_t ignored = swarm_fw_counters(&s->fw)->ignored;
            /* a datagram longer than the limit was read only in part: the library drops it unread */
            swarm_fw_receive_datagram(&s->fw, buf, (size_t)n > RECEIVE_BUFFER ? RECEIVE_BUFFER : (size_t)n);
            if (swarm_fw_last_receive_from_runtime(&s->fw)) {
                if (link->kind == LINK_MAVLINK_UDPIN) {
                    pin(s, &from);
                }
                if (swarm_fw_counters(&s->fw)->ignored != ignored) {
                    /* the runtime's broadcasts, which a firmware ignores: the SIL radio's */
                    standin_physics_radio_out(s, buf, (size_t)n);
                }
            }
        }
    }
}

bool standin_link_send(standin_t *s, const uint8_t *bytes, size_t n)
{
    standin_link_t *link = &s->link;
    ssize_t sent;
    if (standin_offline(s)) {
        return true; /* the cable is cut (or the robot failed): what is sent goes nowhere */
    }
    if (link->kind == LINK_MAVLINK_UDPIN) {
        if (!link->pinned) {
            return false; /* nobody to talk to yet */
        }
        sent = sendto(link->fd, bytes, n, 0, (struct sockaddr *)&link->peer, sizeof link->peer);
    } else {
        sent = send(link->fd, bytes, n, 0);
        if (sent < 0 && errno == ECONNREFUSED) {
            sent = send(link->fd, bytes, n, 0); /* the peer's ICMP refusal of an earlier datagram */
        }
    }
    return sent == (ssize_t)n;
}

bool standin_link_can_send(standin_t *s, uint32_t can_id, const uint8_t *data, uint8_t len, bool fd)
{
    standin_link_t *link = &s->link;
    uint8_t buf[256];
    size_t n;
    if (standin_offline(s)) {
        return true;
    }
    n = can_udp_pack(buf, sizeof buf, can_id, data, len, fd, standin_monotonic_s());
    if (n == 0) {
        return false;
    }
    if (link->v6) {
        return sendto(link->fd, buf, n, 0, (struct sockaddr *)&link->group6, sizeof link->group6) == (ssize_t)n;
    }
    return sendto(link->fd, buf, n, 0, (struct sockaddr *)&link->address, sizeof link->address) == (ssize_t)n;
}
