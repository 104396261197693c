/* One side of bench/bench_dds.py's ping-pong, in C on rcl (no Python, no executor): the DDS floor a
 * compiled per-tick path would stand on.  Same topics, QoS (reliable, KEEP_ALL, volatile), message bytes
 * (a JointState of two floors as CDR) and shape as the Python peer ('a' starts the round trips, 'b' answers):
 *
 *     dds_floor_peer ROLE ROUND_TRIPS READERS_WANTED EXTRA IN_FLIGHT CDR_HEX
 *
 * ROLE a: writes /bench/ping, reads /bench/pong; b: the other way round.  EXTRA: 'a' also writes that many
 * samples per round trip on /bench/extra0.. (half before its answer, half after, as the rig's plant does);
 * IN_FLIGHT: 'a' starts that many round trips at once.  Prints "END {json}" (round_trips_per_s,
 * cpu_per_round_trip_us) at the end, as the Python peer does. */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <unistd.h>

#include <rcl/rcl.h>
#include <rcl/error_handling.h>
#include <rcl/graph.h>
#include <rmw/rmw.h>
#include <rosidl_runtime_c/message_type_support_struct.h>
#include <sensor_msgs/msg/joint_state.h>

#define CHECK(call) do { rcl_ret_t rc_ = (call); if (rc_ != RCL_RET_OK) { \
    fprintf(stderr, "dds_floor_peer: %s failed (%d): %s\n", #call, (int)rc_, rcl_get_error_string().str); \
    exit(1); } } while (0)

#define MAX_EXTRA 16  /* extra topics 'a' writes at most */

static double now_s(clockid_t clock) {
  struct timespec ts;
  clock_gettime(clock, &ts);
  return ts.tv_sec + 1e-9 * ts.tv_nsec;
}

static rcl_publisher_t make_publisher(rcl_node_t *node, const rosidl_message_type_support_t *ts, const char *topic,
                                      const rmw_qos_profile_t *qos) {
  rcl_publisher_t pub = rcl_get_zero_initialized_publisher();
  rcl_publisher_options_t opts = rcl_publisher_get_default_options();
  opts.qos = *qos;
  CHECK(rcl_publisher_init(&pub, node, ts, topic, &opts));
  return pub;
}

static void publish(const rcl_publisher_t *pub, const rcl_serialized_message_t *msg) {
  /* a full KEEP_ALL history blocks and fails after max_blocking_time: offer the sample again */
  while (rcl_publish_serialized_message(pub, msg, NULL) != RCL_RET_OK) rcl_reset_error();
}

int main(int argc, char **argv) {
  if (argc != 7) {
    fprintf(stderr, "usage: dds_floor_peer a|b ROUND_TRIPS READERS_WANTED EXTRA IN_FLIGHT CDR_HEX\n");
    return 2;
  }
  const int is_a = strcmp(argv[1], "a") == 0;
  const long round_trips = atol(argv[2]);
  const size_t readers_wanted = (size_t)atol(argv[3]);
  const int extra = atoi(argv[4]), in_flight = atoi(argv[5]);
  const char *hex = argv[6];
  if (extra < 0 || extra > MAX_EXTRA) {
    fprintf(stderr, "dds_floor_peer: EXTRA %d: use 0 to %d\n", extra, MAX_EXTRA);
    return 2;
  }

  rcl_allocator_t alloc = rcl_get_default_allocator();
  rcl_context_t context = rcl_get_zero_initialized_context();
  rcl_init_options_t init_opts = rcl_get_zero_initialized_init_options();
  CHECK(rcl_init_options_init(&init_opts, alloc));
  CHECK(rcl_init(0, NULL, &init_opts, &context));
  rcl_node_t node = rcl_get_zero_initialized_node();
  rcl_node_options_t node_opts = rcl_node_get_default_options();
  CHECK(rcl_node_init(&node, is_a ? "bench_dds_c_a" : "bench_dds_c_b", "", &context, &node_opts));

  const rosidl_message_type_support_t *ts = ROSIDL_GET_MSG_TYPE_SUPPORT(sensor_msgs, msg, JointState);
  rmw_qos_profile_t qos = rmw_qos_profile_default;
  qos.history = RMW_QOS_POLICY_HISTORY_KEEP_ALL;
  qos.reliability = RMW_QOS_POLICY_RELIABILITY_RELIABLE;
  qos.durability = RMW_QOS_POLICY_DURABILITY_VOLATILE;
  const char *out_topic = is_a ? "/bench/ping" : "/bench/pong", *in_topic = is_a ? "/bench/pong" : "/bench/ping";
  rcl_publisher_t pub = make_publisher(&node, ts, out_topic, &qos);
  rcl_publisher_t extras[MAX_EXTRA];
  const int n_extra = is_a ? extra : 0;
  for (int i = 0; i < n_extra; i++) {
    char topic[32];
    snprintf(topic, sizeof topic, "/bench/extra%d", i);
    extras[i] = make_publisher(&node, ts, topic, &qos);
  }
  rcl_subscription_t sub = rcl_get_zero_initialized_subscription();
  rcl_subscription_options_t sub_opts = rcl_subscription_get_default_options();
  sub_opts.qos = qos;
  CHECK(rcl_subscription_init(&sub, &node, ts, in_topic, &sub_opts));
  rcl_wait_set_t ws = rcl_get_zero_initialized_wait_set();
  CHECK(rcl_wait_set_init(&ws, 1, 0, 0, 0, 0, 0, &context, alloc));

  /* the sample: the bytes the Python peer sends (nodes/wire.JointStateWire) */
  rcl_serialized_message_t data = rmw_get_zero_initialized_serialized_message();
  const size_t len = strlen(hex) / 2;
  CHECK(rmw_serialized_message_init(&data, len, &alloc));
  for (size_t i = 0; i < len; i++) sscanf(hex + 2 * i, "%2hhx", &data.buffer[i]);
  data.buffer_length = len;
  rcl_serialized_message_t got = rmw_get_zero_initialized_serialized_message();
  CHECK(rmw_serialized_message_init(&got, 256, &alloc));

  /* matched: every reader of our topics, and the other side's writer */
  for (;;) {
    size_t subs = 0, pubs = 0, ok = 1;
    CHECK(rcl_publisher_get_subscription_count(&pub, &subs));
    CHECK(rcl_count_publishers(&node, in_topic, &pubs));
    for (int i = 0; i < n_extra; i++) {
      size_t n = 0;
      CHECK(rcl_publisher_get_subscription_count(&extras[i], &n));
      ok &= n >= 1;
    }
    if (subs >= readers_wanted && pubs >= 1 && ok) break;
    usleep(10000);
  }
  usleep(500000);

  long count = 0;
  const double t0 = now_s(CLOCK_MONOTONIC), c0 = now_s(CLOCK_PROCESS_CPUTIME_ID);
  if (is_a)
    for (int i = 0; i < in_flight; i++) publish(&pub, &data);
  while (count < round_trips && now_s(CLOCK_MONOTONIC) - t0 < 120) {
    CHECK(rcl_wait_set_clear(&ws));
    CHECK(rcl_wait_set_add_subscription(&ws, &sub, NULL));
    rcl_ret_t rc = rcl_wait(&ws, RCL_MS_TO_NS(50));
    if (rc == RCL_RET_TIMEOUT) continue;
    if (rc != RCL_RET_OK) CHECK(rc);
    rmw_message_info_t info;
    while (rcl_take_serialized_message(&sub, &got, &info, NULL) == RCL_RET_OK) {
      count++;
      for (int i = 0; i < n_extra / 2; i++) publish(&extras[i], &data);
      publish(&pub, &got);
      for (int i = n_extra / 2; i < n_extra; i++) publish(&extras[i], &data);
    }
  }
  const double wall = now_s(CLOCK_MONOTONIC) - t0, cpu = now_s(CLOCK_PROCESS_CPUTIME_ID) - c0;
  const double n = count > 0 ? (double)count : 1.0;
  printf("END {\"round_trips_per_s\": %.1f, \"cpu_per_round_trip_us\": %.2f, \"switches_per_round_trip\": {}}\n",
         n / wall, 1e6 * cpu / n);
  fflush(stdout);
  if (!is_a) sleep(1);  /* let 'a' take its last answer */
  return 0;
}
