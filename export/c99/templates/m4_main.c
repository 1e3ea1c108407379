/*
 * A minimal Cortex-M4F program around a generated swarm_policy.c, for its linked flash size only
 * (never run): built with SWARM_M4_DECIDE=1 it makes one whole decision, with 0 it makes none;
 * the difference is what the policy adds to a firmware image, newlib's libm included.
 */
#include "swarm_policy.h"

volatile float sensor_input[SWARM_N_SENSORS + 3];
volatile int decided;

int main(void)
{
#if SWARM_M4_DECIDE
    static swarm_robot robot;
    static swarm_neighbour_message messages[2];
    float distances[SWARM_N_SENSORS];
    float pose[3];
    int s;
    for (s = 0; s < SWARM_N_SENSORS; ++s) {
        distances[s] = sensor_input[s];
        messages[0].distances_m[s] = sensor_input[s];
        messages[1].distances_m[s] = sensor_input[s];
    }
    for (s = 0; s < 3; ++s) {
        pose[s] = sensor_input[SWARM_N_SENSORS + s];
        messages[0].pose[s] = sensor_input[s];
        messages[1].pose[s] = sensor_input[s + 1];
    }
    swarm_robot_reset(&robot);
    decided = swarm_robot_decide(&robot, distances, pose, messages, 2, 0);
#else
    decided = (int)sensor_input[0];
#endif
    for (;;) {
    }
}
