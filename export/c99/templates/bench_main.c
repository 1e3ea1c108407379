/*
 * Timing program for a generated swarm_policy.c (host only, POSIX): swarm-export and
 * benchmarks/bench_c_policy.py build it against the sources and read its one JSON line.
 *
 * usage: bench [decisions] [messages]
 * Each tick: 8 own distances in [0, 0.7] m (beyond 0.5 m nothing is seen), a pose, `messages`
 * neighbour messages around it with ages 0, 0.2, 0.4, 0.8 s or none, as benchmarks/bench_policy.py.
 * Timed with clock_gettime around each call: swarm_robot_decide (features + window + network),
 * swarm_features_step alone and swarm_policy_act alone.
 */
#define _POSIX_C_SOURCE 199309L
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

#include "swarm_policy.h"

#define MAX_MESSAGES 64

static uint32_t rng_state = 12345u;

static float uniform(float lo, float hi)
{
    rng_state = rng_state * 1664525u + 1013904223u;
    return lo + (hi - lo) * (float)(rng_state >> 8) / 16777216.0f;
}

static double now_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec * 1e9 + (double)ts.tv_nsec;
}

static int by_value(const void *a, const void *b)
{
    const double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

static double percentile(double *v, int n, double p)
{
    int i = (int)(p * (double)(n - 1) + 0.5);
    qsort(v, (size_t)n, sizeof(double), by_value);
    return v[i];
}

typedef struct tick {
    float distances[SWARM_N_SENSORS];
    float pose[3];
    swarm_neighbour_message messages[MAX_MESSAGES];
} tick;

static void draw(tick *t, int n_messages)
{
    static const double ages[5] = {0.0, 0.2, 0.4, 0.8, -1.0};
    int s, m;
    for (s = 0; s < SWARM_N_SENSORS; ++s) {
        t->distances[s] = uniform(0.0f, 0.7f);
    }
    t->pose[0] = uniform(-1.0f, 1.0f);
    t->pose[1] = uniform(-1.0f, 1.0f);
    t->pose[2] = uniform(-3.14159f, 3.14159f);
    for (m = 0; m < n_messages; ++m) {
        int k = (int)uniform(0.0f, 4.999f);
        t->messages[m].pose[0] = t->pose[0] + uniform(-0.5f, 0.5f);
        t->messages[m].pose[1] = t->pose[1] + uniform(-0.5f, 0.5f);
        t->messages[m].pose[2] = t->pose[2] + uniform(-0.5f, 0.5f);
        for (s = 0; s < SWARM_N_SENSORS; ++s) {
            t->messages[m].distances_m[s] = uniform(0.0f, 0.7f);
        }
        t->messages[m].age_s = ages[k] < 0.0 ? nan("") : ages[k];
    }
}

int main(int argc, char **argv)
{
    const int n = argc > 1 ? atoi(argv[1]) : 20000;
    const int n_messages = argc > 2 ? atoi(argv[2]) : 6;
    double *decide = malloc(sizeof(double) * (size_t)n);
    double *features = malloc(sizeof(double) * (size_t)n);
    double *network = malloc(sizeof(double) * (size_t)n);
    tick *ticks = malloc(sizeof(tick) * 64u);
    swarm_robot robot;
    float step[SWARM_FEATURES];
    long sink = 0;
    int i;
    if (n < 1 || n_messages < 0 || n_messages > MAX_MESSAGES || !decide || !features || !network || !ticks) {
        fprintf(stderr, "usage: bench [decisions >= 1] [messages 0..%d]\n", MAX_MESSAGES);
        return 2;
    }
    for (i = 0; i < 64; ++i) {
        draw(&ticks[i], n_messages);
    }
    swarm_robot_reset(&robot);
    for (i = 0; i < 2000; ++i) { /* warm-up: caches, branch predictors, CPU clock */
        const tick *t = &ticks[i & 63];
        sink += swarm_robot_decide(&robot, t->distances, t->pose, t->messages, n_messages, 0);
    }
    for (i = 0; i < n; ++i) {
        const tick *t = &ticks[i & 63];
        double t0 = now_ns();
        sink += swarm_robot_decide(&robot, t->distances, t->pose, t->messages, n_messages, 0);
        decide[i] = now_ns() - t0;
    }
    for (i = 0; i < n; ++i) {
        const tick *t = &ticks[i & 63];
        double t0 = now_ns();
        sink += swarm_features_step(t->distances, t->pose, t->messages, n_messages, i % SWARM_N_ACTIONS, step, 0);
        features[i] = now_ns() - t0;
    }
    for (i = 0; i < n; ++i) {
        double t0 = now_ns();
        sink += swarm_policy_act((const float (*)[SWARM_FEATURES])robot.window.steps);
        network[i] = now_ns() - t0;
        robot.window.steps[i % SWARM_HISTORY_K][i % SWARM_FEATURES] = uniform(0.0f, 1.0f);
    }
    printf("{\"decisions\": %d, \"messages\": %d, \"decide_ns\": [%.1f, %.1f], \"features_ns\": [%.1f, %.1f], "
           "\"network_ns\": [%.1f, %.1f], \"robot_bytes\": %u, \"sink\": %ld}\n",
           n, n_messages, percentile(decide, n, 0.5), percentile(decide, n, 0.99), percentile(features, n, 0.5),
           percentile(features, n, 0.99), percentile(network, n, 0.5), percentile(network, n, 0.99),
           (unsigned)sizeof(swarm_robot), sink);
    free(decide);
    free(features);
    free(network);
    free(ticks);
    return 0;
}
