/* fuzz_fw.c -- drive the firmware library on inputs: a probe for the Python tests, and a fuzzer.
 *
 *   swarm-fw-fuzz probe CONFIG          line commands on stdin (below), results on stdout
 *   swarm-fw-fuzz replay CONFIG FILE    every input of FILE in order; one result line per input
 *   swarm-fw-fuzz fuzz CONFIG FILE N SEED [no-commands]
 *                                       N inputs mutated from FILE's; a JSON summary; exit 1 when an
 *                                       invariant breaks (the sanitizers abort on memory errors)
 *
 * CONFIG: robot=ID,transport=mavlink|can|canfd,key=HEX64|none,test=0|1,stream=0|1
 *
 * FILE: inputs back to back, each  kind (u8) | length (u32 LE) | bytes:
 *   kind 0: a MAVLink datagram; 1: bytes of a MAVLink serial stream;
 *   kind 2: a CAN frame: id (u32 LE), flags (u8: bit 0 FD), data;
 *   kind 3: the clocks advance by the u32 LE milliseconds in the bytes; kind 4: the monotonic clock only.
 *
 * The HAL here is a fake: clocks set by the inputs (monotonic starts at 1000 ms, wall clock at
 * 1,800,000,000 s), fixed sensing, and everything sent printed (probe) or counted (fuzz).
 *
 * Probe commands (one a line): clock MS (advance); poll; sample; sense D0..D7 X Y YAW TIME_MS VALID;
 * rx HEX (datagram); rxs HEX (stream bytes); can ID HEX FD; counters; quit.
 * Probe output lines: "tx HEX", "cantx ID HEX FD", "wheels L R", "reboot", "counters {...}".
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "swarm_fw.h"

/* ---- the fake HAL ------------------------------------------------------------------------------ */
typedef struct {
    uint32_t millis;
    uint64_t unix_ms;
    float distances[SWARM_N_SENSORS];
    swarm_pose_t pose;
    bool pose_valid;
    bool print;        /* probe: print what is sent */
    bool moved;        /* the wheels were set to a nonzero speed */
    uint32_t sent, can_sent, reboots;
} fake_hal_t;

uint32_t swarm_hal_millis(void *hal) { return ((fake_hal_t *)hal)->millis; }
uint64_t swarm_hal_unix_ms(void *hal) { return ((fake_hal_t *)hal)->unix_ms; }

void swarm_hal_read_distances(void *hal, float distances_m[SWARM_N_SENSORS])
{
    memcpy(distances_m, ((fake_hal_t *)hal)->distances, sizeof(float) * SWARM_N_SENSORS);
}

bool swarm_hal_read_pose(void *hal, swarm_pose_t *pose)
{
    fake_hal_t *h = (fake_hal_t *)hal;
    *pose = h->pose;
    return h->pose_valid;
}

void swarm_hal_set_wheels(void *hal, float left_mps, float right_mps)
{
    fake_hal_t *h = (fake_hal_t *)hal;
    if (left_mps != 0.0f || right_mps != 0.0f) {
        h->moved = true;
    }
    if (h->print) {
        printf("wheels %.9g %.9g\n", (double)left_mps, (double)right_mps);
    }
}

static void print_hex(const uint8_t *p, size_t n)
{
    size_t i;
    for (i = 0; i < n; i++) {
        printf("%02x", p[i]);
    }
}

bool swarm_hal_send(void *hal, const uint8_t *bytes, size_t n)
{
    fake_hal_t *h = (fake_hal_t *)hal;
    h->sent++;
    if (h->print) {
        printf("tx ");
        print_hex(bytes, n);
        printf("\n");
    }
    return true;
}

bool swarm_hal_can_send(void *hal, uint32_t can_id, const uint8_t *data, uint8_t len, bool fd)
{
    fake_hal_t *h = (fake_hal_t *)hal;
    h->can_sent++;
    if (h->print) {
        printf("cantx %08x ", can_id);
        print_hex(data, len);
        printf(" %d\n", fd ? 1 : 0);
    }
    return true;
}

void swarm_hal_reboot(void *hal)
{
    fake_hal_t *h = (fake_hal_t *)hal;
    h->reboots++;
    if (h->print) {
        printf("reboot\n");
    }
}

/* ---- configuration ----------------------------------------------------------------------------- */
static uint8_t g_key[32];

static int hex_value(char c)
{
    if (c >= '0' && c <= '9') return c - '0';
    if (c >= 'a' && c <= 'f') return c - 'a' + 10;
    if (c >= 'A' && c <= 'F') return c - 'A' + 10;
    return -1;
}

static size_t parse_hex(const char *s, uint8_t *out, size_t cap)
{
    size_t n = 0;
    while (s[0] && s[1] && n < cap) {
        int hi = hex_value(s[0]), lo = hex_value(s[1]);
        if (hi < 0 || lo < 0) {
            break;
        }
        out[n++] = (uint8_t)(hi * 16 + lo);
        s += 2;
    }
    return n;
}

static int configure(const char *text, swarm_fw_config_t *cfg, fake_hal_t *hal)
{
    char buf[512];
    char *item;
    memset(hal, 0, sizeof *hal);
    hal->millis = 1000u;
    hal->unix_ms = 1800000000000ull;
    *cfg = swarm_fw_default_config(1, SWARM_TRANSPORT_MAVLINK);
    cfg->hal = hal;
    strncpy(buf, text, sizeof buf - 1);
    buf[sizeof buf - 1] = 0;
    for (item = strtok(buf, ","); item != NULL; item = strtok(NULL, ",")) {
        if (strncmp(item, "robot=", 6) == 0) {
            cfg->robot_id = (uint8_t)atoi(item + 6);
        } else if (strcmp(item, "transport=mavlink") == 0) {
            cfg->transport = SWARM_TRANSPORT_MAVLINK;
        } else if (strcmp(item, "transport=can") == 0) {
            cfg->transport = SWARM_TRANSPORT_CAN;
        } else if (strcmp(item, "transport=canfd") == 0) {
            cfg->transport = SWARM_TRANSPORT_CAN_FD;
        } else if (strcmp(item, "key=none") == 0) {
            cfg->swarm_key = NULL;
        } else if (strncmp(item, "key=", 4) == 0 && parse_hex(item + 4, g_key, 32) == 32) {
            cfg->swarm_key = g_key;
        } else if (strncmp(item, "test=", 5) == 0) {
            cfg->test_commands = atoi(item + 5) != 0;
        } else if (strncmp(item, "stream=", 7) == 0) {
            cfg->serial_stream = atoi(item + 7) != 0;
        } else if (strncmp(item, "demand=", 7) == 0) {
            cfg->frames_on_demand = atoi(item + 7) != 0;
        } else {
            fprintf(stderr, "swarm-fw-fuzz: unknown configuration item %s\n", item);
            return -1;
        }
    }
    return 0;
}

static void print_counters(const swarm_fw_t *fw)
{
    const swarm_fw_counters_t *c = swarm_fw_counters(fw);
    printf("counters {\"frames_sent\":%u,\"heartbeats_sent\":%u,\"commands\":%u,\"heartbeats_heard\":%u,"
           "\"malformed\":%u,\"rejected\":%u,\"ignored\":%u,\"dropped\":%u,\"echoes\":%u,\"oversize\":%u,"
           "\"over_budget\":%u,\"watchdog_stops\":%u,\"duplicate_heartbeats\":%u,\"test_commands\":%u,"
           "\"frames_paused\":%u,\"status\":%u,\"frame_seq\":%u}\n",
           c->frames_sent, c->heartbeats_sent, c->commands, c->heartbeats_heard, c->malformed, c->rejected,
           c->ignored, c->dropped, c->echoes, c->oversize, c->over_budget, c->watchdog_stops,
           c->duplicate_heartbeats, c->test_commands, c->frames_paused, swarm_fw_status(fw), swarm_fw_frame_seq(fw));
}

/* ---- inputs ------------------------------------------------------------------------------------ */
#define MAX_INPUT 4096

typedef struct {
    uint8_t kind;
    uint32_t n;
    uint8_t bytes[MAX_INPUT];
} input_t;

static void apply(swarm_fw_t *fw, fake_hal_t *hal, const input_t *in)
{
    if (in->kind == 0) {
        swarm_fw_receive_datagram(fw, in->bytes, in->n);
    } else if (in->kind == 1) {
        swarm_fw_receive_bytes(fw, in->bytes, in->n);
    } else if (in->kind == 2 && in->n >= 5) {
        uint32_t id = (uint32_t)in->bytes[0] | ((uint32_t)in->bytes[1] << 8) | ((uint32_t)in->bytes[2] << 16) |
                      ((uint32_t)in->bytes[3] << 24);
        uint32_t len = in->n - 5u;
        swarm_fw_receive_can(fw, id, in->bytes + 5, (uint8_t)(len > 255u ? 255u : len), (in->bytes[4] & 1u) != 0);
    } else if ((in->kind == 3 || in->kind == 4) && in->n >= 4) {
        uint32_t ms = (uint32_t)in->bytes[0] | ((uint32_t)in->bytes[1] << 8) | ((uint32_t)in->bytes[2] << 16) |
                      ((uint32_t)in->bytes[3] << 24);
        hal->millis += ms;
        if (in->kind == 3) {
            hal->unix_ms += ms;
        }
    }
    swarm_fw_poll(fw);
}

static size_t load_inputs(const char *path, input_t **out)
{
    FILE *f = fopen(path, "rb");
    size_t count = 0, cap = 0;
    input_t *list = NULL;
    uint8_t head[5];
    if (f == NULL) {
        fprintf(stderr, "swarm-fw-fuzz: cannot open %s\n", path);
        exit(2);
    }
    while (fread(head, 1, 5, f) == 5) {
        uint32_t n = (uint32_t)head[1] | ((uint32_t)head[2] << 8) | ((uint32_t)head[3] << 16) | ((uint32_t)head[4] << 24);
        if (n > MAX_INPUT) {
            fprintf(stderr, "swarm-fw-fuzz: an input of %u bytes (limit %d)\n", n, MAX_INPUT);
            exit(2);
        }
        if (count == cap) {
            cap = cap ? 2 * cap : 64;
            list = (input_t *)realloc(list, cap * sizeof *list);
            if (list == NULL) {
                exit(2);
            }
        }
        list[count].kind = head[0];
        list[count].n = n;
        if (fread(list[count].bytes, 1, n, f) != n) {
            break;
        }
        count++;
    }
    fclose(f);
    *out = list;
    return count;
}

/* ---- replay: one line per input with what it did ------------------------------------------------ */
static int replay(swarm_fw_t *fw, fake_hal_t *hal, const char *path)
{
    input_t *inputs;
    size_t n = load_inputs(path, &inputs), i;
    for (i = 0; i < n; i++) {
        swarm_fw_counters_t before = *swarm_fw_counters(fw);
        const swarm_fw_counters_t *after;
        float v = 0, w = 0;
        int8_t action = 0;
        uint32_t seq = 0;
        apply(fw, hal, &inputs[i]);
        after = swarm_fw_counters(fw);
        printf("%u %u %u %u %u %u %u %u %u", after->malformed - before.malformed, after->rejected - before.rejected,
               after->ignored - before.ignored, after->commands - before.commands,
               after->heartbeats_heard - before.heartbeats_heard, after->echoes - before.echoes,
               after->dropped - before.dropped, after->oversize - before.oversize,
               after->over_budget - before.over_budget);
        if (after->commands != before.commands && swarm_fw_current_command(fw, &v, &w, &action, &seq)) {
            printf(" %.9g %.9g %d %u", (double)v, (double)w, action, seq);
        }
        printf("\n");
    }
    free(inputs);
    return 0;
}

/* ---- fuzz: mutations of the corpus ------------------------------------------------------------- */
static uint64_t g_rng = 88172645463325252ull;

static uint64_t next_random(void)
{
    /* xorshift64* */
    g_rng ^= g_rng >> 12;
    g_rng ^= g_rng << 25;
    g_rng ^= g_rng >> 27;
    return g_rng * 2685821657736338717ull;
}

static uint32_t below(uint32_t n) { return n ? (uint32_t)(next_random() % n) : 0u; }

static void mutate(input_t *in, const input_t *corpus, size_t corpus_n)
{
    unsigned ops = 1u + below(4), k;
    for (k = 0; k < ops; k++) {
        uint32_t at = below(in->n + 1u);
        switch (below(11)) {
        case 0: /* flip a bit */
            if (in->n) in->bytes[below(in->n)] ^= (uint8_t)(1u << below(8));
            break;
        case 1: /* a random byte */
            if (in->n) in->bytes[below(in->n)] = (uint8_t)next_random();
            break;
        case 2: /* insert a byte (often a magic byte) */
            if (in->n < MAX_INPUT) {
                memmove(in->bytes + at + 1, in->bytes + at, in->n - at);
                in->bytes[at] = below(2) ? 0xFDu : (uint8_t)next_random();
                in->n++;
            }
            break;
        case 3: /* delete a byte */
            if (in->n && at < in->n) {
                memmove(in->bytes + at, in->bytes + at + 1, in->n - at - 1);
                in->n--;
            }
            break;
        case 4: /* cut short */
            in->n = below(in->n + 1u);
            break;
        case 5: { /* append another input (several frames in one datagram, or a spliced one) */
            const input_t *other = &corpus[below((uint32_t)corpus_n)];
            uint32_t take = other->n < MAX_INPUT - in->n ? other->n : MAX_INPUT - in->n;
            memcpy(in->bytes + in->n, other->bytes, take);
            in->n += take;
            break;
        }
        case 6: /* repeat the whole input up to the size limit and beyond (oversize, budgets) */
            while (in->n && in->n * 2 <= MAX_INPUT && below(3)) {
                memcpy(in->bytes + in->n, in->bytes, in->n);
                in->n *= 2;
            }
            break;
        case 7: /* a length byte or flag byte of a MAVLink header */
            if (in->n > 2) in->bytes[1 + below(2)] = (uint8_t)next_random();
            break;
        case 8: /* junk of random length */
            {
                uint32_t junk = below(64), j;
                for (j = 0; j < junk && in->n < MAX_INPUT; j++) {
                    in->bytes[in->n++] = (uint8_t)next_random();
                }
            }
            break;
        case 9: /* interesting values: 0x00, 0xFF, 0xFD, 0xFE */
            if (in->n) {
                static const uint8_t values[] = {0x00, 0xFF, 0xFD, 0xFE, 0x7F, 0x80};
                in->bytes[below(in->n)] = values[below(sizeof values)];
            }
            break;
        default: /* nothing: the input itself (replays) */
            break;
        }
    }
}

static int fuzz(swarm_fw_t *fw, fake_hal_t *hal, const char *path, unsigned long n_inputs, unsigned long seed,
                bool expect_no_commands, swarm_transport_t transport)
{
    input_t *corpus;
    input_t in;
    size_t corpus_n = load_inputs(path, &corpus);
    unsigned long i, acted = 0, uncounted = 0;
    const swarm_fw_counters_t *c;
    g_rng ^= (uint64_t)seed * 0x9E3779B97F4A7C15ull;
    if (corpus_n == 0) {
        fprintf(stderr, "swarm-fw-fuzz: empty corpus\n");
        return 2;
    }
    for (i = 0; i < n_inputs; i++) {
        swarm_fw_counters_t before = *swarm_fw_counters(fw);
        uint32_t sum_before, sum_after;
        if (below(16) == 0) { /* random bytes, any length up to past the datagram limit */
            uint32_t j;
            in.kind = transport == SWARM_TRANSPORT_MAVLINK ? (uint8_t)below(2) : 2u;
            in.n = below(below(8) == 0 ? MAX_INPUT : 300u);
            for (j = 0; j < in.n; j++) {
                in.bytes[j] = (uint8_t)next_random();
            }
        } else {
            in = corpus[below((uint32_t)corpus_n)];
            mutate(&in, corpus, corpus_n);
        }
        if (below(32) == 0) { /* time passes: watchdog, expiries, signing windows */
            uint32_t ms = below(3000);
            hal->millis += ms;
            hal->unix_ms += ms;
        }
        apply(fw, hal, &in);
        c = swarm_fw_counters(fw);
        if (c->commands != before.commands) {
            acted++;
        }
        sum_before = before.malformed + before.rejected + before.ignored + before.commands + before.heartbeats_heard +
                     before.echoes;
        sum_after = c->malformed + c->rejected + c->ignored + c->commands + c->heartbeats_heard + c->echoes;
        if (in.kind == 0 && in.n > 0 && sum_after == sum_before) {
            uncounted++; /* a datagram that left no trace */
        }
    }
    c = swarm_fw_counters(fw);
    printf("{\"inputs\": %lu, \"seed\": %lu, \"acted_on\": %lu, \"uncounted_datagrams\": %lu, \"wheels_moved\": %s, "
           "\"malformed\": %u, \"rejected\": %u, \"ignored\": %u, \"commands\": %u, \"oversize\": %u, "
           "\"over_budget\": %u}\n",
           n_inputs, seed, acted, uncounted, hal->moved ? "true" : "false", c->malformed, c->rejected, c->ignored,
           c->commands, c->oversize, c->over_budget);
    free(corpus);
    if (expect_no_commands && (acted != 0 || hal->moved)) {
        fprintf(stderr, "swarm-fw-fuzz: INVARIANT BROKEN: %lu inputs were acted on\n", acted);
        return 1;
    }
    if (uncounted != 0) {
        fprintf(stderr, "swarm-fw-fuzz: INVARIANT BROKEN: %lu datagrams were not counted\n", uncounted);
        return 1;
    }
    return 0;
}

/* ---- probe ------------------------------------------------------------------------------------- */
static int probe(swarm_fw_t *fw, fake_hal_t *hal)
{
    static char line[16384];
    static uint8_t bytes[8192];
    hal->print = true;
    while (fgets(line, sizeof line, stdin) != NULL) {
        char *arg = strchr(line, ' ');
        size_t n;
        line[strcspn(line, "\r\n")] = 0;
        if (arg != NULL) {
            *arg++ = 0;
        }
        if (strcmp(line, "clock") == 0 && arg) {
            uint32_t ms = (uint32_t)strtoul(arg, NULL, 10);
            hal->millis += ms;
            hal->unix_ms += ms;
        } else if (strcmp(line, "poll") == 0) {
            swarm_fw_poll(fw);
        } else if (strcmp(line, "sample") == 0) {
            swarm_fw_sample_ready(fw);
        } else if (strcmp(line, "sense") == 0 && arg) {
            unsigned k;
            char *p = arg;
            for (k = 0; k < SWARM_N_SENSORS; k++) {
                hal->distances[k] = strtof(p, &p);
            }
            hal->pose.x_m = strtof(p, &p);
            hal->pose.y_m = strtof(p, &p);
            hal->pose.yaw_rad = strtof(p, &p);
            hal->pose.time_ms = (uint32_t)strtoul(p, &p, 10);
            hal->pose_valid = strtol(p, &p, 10) != 0;
        } else if (strcmp(line, "rx") == 0 && arg) {
            n = parse_hex(arg, bytes, sizeof bytes);
            swarm_fw_receive_datagram(fw, bytes, n);
        } else if (strcmp(line, "rxs") == 0 && arg) {
            n = parse_hex(arg, bytes, sizeof bytes);
            swarm_fw_receive_bytes(fw, bytes, n);
        } else if (strcmp(line, "can") == 0 && arg) {
            char *p = arg;
            uint32_t id = (uint32_t)strtoul(p, &p, 16);
            while (*p == ' ') p++;
            n = parse_hex(p, bytes, sizeof bytes);
            p += 2 * n;
            swarm_fw_receive_can(fw, id, bytes, (uint8_t)n, strtol(p, NULL, 10) != 0);
        } else if (strcmp(line, "counters") == 0) {
            print_counters(fw);
        } else if (strcmp(line, "quit") == 0) {
            break;
        }
        fflush(stdout);
    }
    return 0;
}

int main(int argc, char **argv)
{
    static swarm_fw_t fw;
    static fake_hal_t hal;
    swarm_fw_config_t cfg;
    if (argc < 3 || configure(argv[2], &cfg, &hal) != 0 || swarm_fw_init(&fw, &cfg) != 0) {
        fprintf(stderr, "usage: swarm-fw-fuzz probe|replay|fuzz CONFIG [FILE [N SEED [no-commands]]]\n");
        return 2;
    }
    if (strcmp(argv[1], "probe") == 0) {
        return probe(&fw, &hal);
    }
    if (strcmp(argv[1], "replay") == 0 && argc >= 4) {
        return replay(&fw, &hal, argv[3]);
    }
    if (strcmp(argv[1], "fuzz") == 0 && argc >= 6) {
        return fuzz(&fw, &hal, argv[3], strtoul(argv[4], NULL, 10), strtoul(argv[5], NULL, 10),
                    argc >= 7 && strcmp(argv[6], "no-commands") == 0, cfg.transport);
    }
    fprintf(stderr, "usage: swarm-fw-fuzz probe|replay|fuzz CONFIG [FILE [N SEED [no-commands]]]\n");
    return 2;
}
