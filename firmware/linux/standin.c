/* standin.c -- swarm-fw-standin: the reference firmware as a robot process on Linux (see standin.h).
 *
 *   swarm-fw-standin --robot-id N --link ADDRESS [--signing-key FILE] [--physics HOST:PORT]
 *                    [--fd] [--test-commands] [--log FILE] [--die-with-parent] [--quiet]
 *
 *   ADDRESS: mavlink:udpin:HOST:PORT (listen, as a robot's radio), mavlink:udpout:HOST:PORT,
 *            can:udp_multicast:GROUP:PORT or [IPV6-GROUP]:PORT (python-can's wire format; --fd for CAN FD frames)
 *
 * Exit codes: 0 stopped by SIGTERM/SIGINT (wheels stopped and SHUTDOWN said first), 2 a refused argument (one
 * line "swarm-fw-standin: error: ..." on stderr), 1 an internal error.
 *
 * --log FILE appends JSON lines: start, pinned, command, wheels, status, reboot, shutdown,
 * counters (every second) and exit; "t_s" is CLOCK_MONOTONIC in seconds, the clock Python's
 * time.monotonic() reads, so a test can time the firmware's reactions against its own clock.
 */
#define _DEFAULT_SOURCE /* sockets and multicast beside C99 */
#include <errno.h>
#include <poll.h>
#include <signal.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <time.h>
#include <unistd.h>
#ifdef __linux__
#include <sys/prctl.h>
#endif

#include "standin.h"

#define PROG "swarm-fw-standin"
#define COUNTERS_PERIOD_MS 1000u
#define LONGEST_SLEEP_MS 50

static volatile sig_atomic_t g_stop = 0;

static void on_signal(int sig)
{
    (void)sig;
    g_stop = 1;
}

/* ---- clocks and log ----------------------------------------------------------------------------- */
double standin_monotonic_s(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + (double)ts.tv_nsec / 1e9;
}

uint32_t standin_now_ms(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (uint32_t)((uint64_t)ts.tv_sec * 1000u + (uint64_t)ts.tv_nsec / 1000000u);
}

void standin_log(standin_t *s, const char *event, const char *fields_json)
{
    if (s->log == NULL) {
        return;
    }
    fprintf(s->log, "{\"event\":\"%s\",\"t_s\":%.6f,\"robot_id\":%u%s%s}\n", event, standin_monotonic_s(),
            (unsigned)s->robot_id, fields_json && *fields_json ? "," : "", fields_json ? fields_json : "");
    fflush(s->log);
}

static const char *status_name(uint8_t status)
{
    static const char *const names[] = {"OK", "STOPPED_BY_TIMEOUT", "FAULT", "BOOTING", "SHUTDOWN"};
    return status < sizeof names / sizeof names[0] ? names[status] : "?";
}

static void log_counters(standin_t *s, const char *event)
{
    const swarm_fw_counters_t *c = swarm_fw_counters(&s->fw);
    char fields[1024];
    snprintf(fields, sizeof fields,
             "\"status\":\"%s\",\"frame_seq\":%u,\"counters\":{\"frames_sent\":%u,\"heartbeats_sent\":%u,"
             "\"send_errors\":%u,\"commands\":%u,\"heartbeats_heard\":%u,\"malformed\":%u,\"rejected\":%u,"
             "\"ignored\":%u,\"dropped\":%u,\"echoes\":%u,\"oversize\":%u,\"over_budget\":%u,"
             "\"watchdog_stops\":%u,\"duplicate_heartbeats\":%u,\"test_commands\":%u,\"frames_paused\":%u}",
             status_name(swarm_fw_status(&s->fw)), swarm_fw_frame_seq(&s->fw), c->frames_sent, c->heartbeats_sent,
             c->send_errors, c->commands, c->heartbeats_heard, c->malformed, c->rejected, c->ignored, c->dropped,
             c->echoes, c->oversize, c->over_budget, c->watchdog_stops, c->duplicate_heartbeats, c->test_commands,
             c->frames_paused);
    standin_log(s, event, fields);
}

/* ---- the HAL ------------------------------------------------------------------------------------ */
uint32_t swarm_hal_millis(void *hal)
{
    (void)hal;
    return standin_now_ms();
}

uint64_t swarm_hal_unix_ms(void *hal)
{
    struct timespec ts;
    (void)hal;
    clock_gettime(CLOCK_REALTIME, &ts);
    return (uint64_t)ts.tv_sec * 1000u + (uint64_t)ts.tv_nsec / 1000000u;
}

void swarm_hal_read_distances(void *hal, float distances_m[SWARM_N_SENSORS])
{
    memcpy(distances_m, ((standin_t *)hal)->physics.distances, sizeof(float) * SWARM_N_SENSORS);
}

bool swarm_hal_read_pose(void *hal, swarm_pose_t *pose)
{
    standin_t *s = (standin_t *)hal;
    *pose = s->physics.pose;
    return s->physics.pose_valid;
}

void swarm_hal_set_wheels(void *hal, float left_mps, float right_mps)
{
    standin_t *s = (standin_t *)hal;
    char fields[160];
    standin_physics_tick(s); /* own physics: integrate up to now with the old speeds */
    if (left_mps != s->physics.left_mps || right_mps != s->physics.right_mps) {
        snprintf(fields, sizeof fields, "\"left_mps\":%.9g,\"right_mps\":%.9g", (double)left_mps, (double)right_mps);
        standin_log(s, "wheels", fields);
    }
    s->physics.left_mps = left_mps;
    s->physics.right_mps = right_mps;
    standin_physics_wheels(s);
}

bool swarm_hal_send(void *hal, const uint8_t *bytes, size_t n) { return standin_link_send((standin_t *)hal, bytes, n); }

bool swarm_hal_can_send(void *hal, uint32_t can_id, const uint8_t *data, uint8_t len, bool fd)
{
    return standin_link_can_send((standin_t *)hal, can_id, data, len, fd);
}

void swarm_hal_reboot(void *hal) { ((standin_t *)hal)->reboot = true; }

/* ---- arguments ---------------------------------------------------------------------------------- */
static void usage_error(const char *fmt, ...)
{
    va_list ap;
    fprintf(stderr, "%s: error: ", PROG);
    va_start(ap, fmt);
    vfprintf(stderr, fmt, ap);
    va_end(ap);
    fprintf(stderr, "\n");
    exit(2);
}

static int hex_digit(int c)
{
    if (c >= '0' && c <= '9') return c - '0';
    if (c >= 'a' && c <= 'f') return c - 'a' + 10;
    if (c >= 'A' && c <= 'F') return c - 'A' + 10;
    return -1;
}

/* the swarm key file, as runtime/keys.py reads it: 32 raw bytes or 64 hex digits, private */
static void load_key(const char *path, uint8_t key[32])
{
    struct stat st;
    uint8_t buf[130];
    size_t n, k;
    FILE *f;
    if (stat(path, &st) != 0) {
        usage_error("--signing-key %s: %s", path, strerror(errno));
    }
    if (st.st_mode & 077) {
        usage_error("--signing-key %s may be read or written by other users; chmod 600 %s", path, path);
    }
    f = fopen(path, "rb");
    if (f == NULL) {
        usage_error("--signing-key %s: %s", path, strerror(errno));
    }
    n = fread(buf, 1, sizeof buf, f);
    fclose(f);
    /* 32 bytes are a raw key whatever they hold (as runtime/keys.py reads it): a raw key may end
       in a byte that looks like whitespace, so only a hex key file is stripped */
    if (n == 32) {
        memcpy(key, buf, 32);
        return;
    }
    while (n > 0 && (buf[n - 1] == '\n' || buf[n - 1] == '\r' || buf[n - 1] == ' ' || buf[n - 1] == '\t')) {
        n--; /* a hex key file may end with a newline */
    }
    if (n == 64) {
        for (k = 0; k < 32; k++) {
            int hi = hex_digit(buf[2 * k]), lo = hex_digit(buf[2 * k + 1]);
            if (hi < 0 || lo < 0) {
                break;
            }
            key[k] = (uint8_t)(hi * 16 + lo);
        }
        if (k == 32) {
            return;
        }
    }
    usage_error("--signing-key %s must hold 32 raw bytes or 64 hex digits", path);
}

typedef struct {
    long robot_id;
    const char *link, *key_file, *physics, *log;
    bool fd, test_commands, die_with_parent;
} options_t;

static options_t parse(int argc, char **argv)
{
    options_t o;
    int k;
    memset(&o, 0, sizeof o);
    for (k = 1; k < argc; k++) {
        const char *a = argv[k];
        const char *next = k + 1 < argc ? argv[k + 1] : NULL;
        if (strcmp(a, "--help") == 0 || strcmp(a, "-h") == 0) {
            printf("usage: %s --robot-id N --link ADDRESS [--signing-key FILE] [--physics HOST:PORT] [--fd]\n"
                   "       [--test-commands] [--log FILE] [--die-with-parent] [--quiet]\n"
                   "The reference swarm firmware as a robot process (docs/firmware.md).\n", PROG);
            exit(0);
        } else if (strcmp(a, "--version") == 0) {
            printf("%s %s\n", PROG, SWARM_FW_VERSION);
            exit(0);
        } else if (strcmp(a, "--fd") == 0) {
            o.fd = true;
        } else if (strcmp(a, "--test-commands") == 0) {
            o.test_commands = true;
        } else if (strcmp(a, "--die-with-parent") == 0) {
            o.die_with_parent = true;
        } else if (strcmp(a, "--quiet") == 0 || strcmp(a, "-q") == 0) {
            /* nothing is printed but errors anyway */
        } else if (next != NULL && strcmp(a, "--robot-id") == 0) {
            char *end;
            o.robot_id = strtol(next, &end, 10);
            if (*end != 0) {
                o.robot_id = -1;
            }
            k++;
        } else if (next != NULL && strcmp(a, "--link") == 0) {
            o.link = argv[++k];
        } else if (next != NULL && (strcmp(a, "--signing-key") == 0 || strcmp(a, "--key-file") == 0)) {
            /* --signing-key as in every swarm-* command; --key-file: the spelling before 0.2.0, one more release */
            o.key_file = argv[++k];
        } else if (next != NULL && strcmp(a, "--physics") == 0) {
            o.physics = argv[++k];
        } else if (next != NULL && strcmp(a, "--log") == 0) {
            o.log = argv[++k];
        } else {
            usage_error("unknown or incomplete argument %s (see --help)", a);
        }
    }
    if (o.robot_id < 1 || o.robot_id > SWARM_MAX_ROBOT_ID) {
        usage_error("--robot-id must be an integer in 1..%d", SWARM_MAX_ROBOT_ID);
    }
    if (o.link == NULL) {
        usage_error("--link is required (mavlink:udpin:HOST:PORT, mavlink:udpout:HOST:PORT or "
                    "can:udp_multicast:GROUP:PORT or [IPV6-GROUP]:PORT)");
    }
    return o;
}

/* ---- the loop ----------------------------------------------------------------------------------- */
static void start_firmware(standin_t *s, uint64_t signing_floor)
{
    s->cfg.signing_timestamp_floor = signing_floor; /* kept across a reboot, as in non-volatile memory */
    if (swarm_fw_init(&s->fw, &s->cfg) != 0) {
        fprintf(stderr, "%s: error: the firmware refused its configuration\n", PROG);
        exit(1);
    }
}

static void log_changes(standin_t *s, uint32_t *commands, uint8_t *status, bool *heard)
{
    const swarm_fw_counters_t *c = swarm_fw_counters(&s->fw);
    char fields[200];
    if (c->commands != *commands) {
        float v = 0, w = 0;
        int8_t action = -1;
        uint32_t seq = 0;
        if (swarm_fw_current_command(&s->fw, &v, &w, &action, &seq)) {
            snprintf(fields, sizeof fields, "\"linear_mps\":%.9g,\"angular_radps\":%.9g,\"action\":%d,\"seq\":%u",
                     (double)v, (double)w, action, seq);
            standin_log(s, "command", fields);
        }
        *commands = c->commands;
    }
    if (swarm_fw_runtime_heard(&s->fw) != *heard) {
        *heard = swarm_fw_runtime_heard(&s->fw);
        standin_physics_wheels(s); /* the bridge starts the episode once every robot's runtime is here */
    }
    if (swarm_fw_status(&s->fw) != *status) {
        *status = swarm_fw_status(&s->fw);
        snprintf(fields, sizeof fields, "\"status\":\"%s\"", status_name(*status));
        standin_log(s, "status", fields);
    }
}

int main(int argc, char **argv)
{
    static standin_t s;
    options_t o = parse(argc, argv);
    char error[256];
    struct sigaction sa;
    uint32_t commands = 0, counters_due;
    uint8_t status = SWARM_STATUS_OK;
    bool heard = false;
#ifdef __linux__
    if (o.die_with_parent) {
        prctl(PR_SET_PDEATHSIG, SIGTERM); /* a supervisor that dies takes its robots with it */
    }
#endif
    memset(&s, 0, sizeof s);
    s.robot_id = (uint8_t)o.robot_id;
    if (o.key_file != NULL) {
        load_key(o.key_file, s.key);
    }
    if (o.log != NULL && (s.log = fopen(o.log, "a")) == NULL) {
        usage_error("--log %s: %s", o.log, strerror(errno));
    }
    if (standin_link_open(&s.link, o.link, error, sizeof error) != 0 ||
        standin_physics_open(&s.physics, o.physics, error, sizeof error) != 0) {
        usage_error("%s", error);
    }
    s.link.can_fd = o.fd;
    s.cfg = swarm_fw_default_config(s.robot_id, s.link.kind == LINK_CAN_UDP
                                                    ? (o.fd ? SWARM_TRANSPORT_CAN_FD : SWARM_TRANSPORT_CAN)
                                                    : SWARM_TRANSPORT_MAVLINK);
    s.cfg.swarm_key = o.key_file != NULL ? s.key : NULL;
    s.cfg.frames_on_demand = o.physics != NULL; /* with the twin, a frame follows each twin step */
    s.cfg.test_commands = o.test_commands;
    s.cfg.hal = &s;
    memset(&sa, 0, sizeof sa);
    sa.sa_handler = on_signal;
    sigaction(SIGTERM, &sa, NULL);
    sigaction(SIGINT, &sa, NULL);
    signal(SIGPIPE, SIG_IGN);
    start_firmware(&s, 0);
    snprintf(error, sizeof error, "\"link\":\"%s\",\"physics\":\"%s\",\"signed\":%s,\"test_commands\":%s,"
             "\"version\":\"%s\"", o.link, o.physics ? o.physics : "own", o.key_file ? "true" : "false",
             o.test_commands ? "true" : "false", SWARM_FW_VERSION);
    standin_log(&s, "start", error);
    counters_due = standin_now_ms() + COUNTERS_PERIOD_MS;
    while (!g_stop) {
        struct pollfd fds[2];
        nfds_t nfds = 1;
        int32_t wait = (int32_t)(swarm_fw_next_deadline_ms(&s.fw) - standin_now_ms());
        fds[0].fd = s.link.fd;
        fds[0].events = POLLIN;
        if (s.physics.fd >= 0) {
            fds[1].fd = s.physics.fd;
            fds[1].events = POLLIN;
            nfds = 2;
        }
        if (wait > LONGEST_SLEEP_MS) {
            wait = LONGEST_SLEEP_MS;
        }
        if (poll(fds, nfds, wait < 0 ? 0 : wait) < 0 && errno != EINTR) {
            fprintf(stderr, "%s: error: poll: %s\n", PROG, strerror(errno));
            return 1;
        }
        standin_physics_receive(&s);
        standin_link_receive(&s);
        standin_physics_tick(&s);
        if (!standin_offline(&s)) {
            swarm_fw_poll(&s.fw); /* a failed robot's firmware does nothing */
        }
        log_changes(&s, &commands, &status, &heard);
        if (s.reboot) {
            uint64_t floor = swarm_fw_signing_timestamp(&s.fw);
            s.reboot = false;
            standin_log(&s, "reboot", "\"reason\":\"test command\"");
            start_firmware(&s, floor); /* seq back to 0, no command, wheels stopped */
            s.link.pinned = false;     /* a rebooted robot has forgotten whom it talked to */
            commands = 0;
        }
        if (swarm_fw_reached(standin_now_ms(), counters_due)) {
            log_counters(&s, "counters");
            counters_due = standin_now_ms() + COUNTERS_PERIOD_MS;
        }
    }
    if (swarm_fw_status(&s.fw) != SWARM_STATUS_SHUTDOWN) {
        swarm_fw_shutdown(&s.fw); /* a robot that powers down stops its wheels and tells its runtime */
    }
    log_counters(&s, "exit");
    if (s.log != NULL) {
        fclose(s.log);
    }
    return 0;
}
