/*
 * trr_servo.h - joint-to-pulse mapping and the 250 ms failsafe of the reference hand firmware.
 *
 * Plain C99, no Arduino dependency. The host already clamps and rate-limits the angles; this
 * layer clamps again to the firmware's own joint limits and to the servo pulse range, and
 * drives every joint to its safe pose when no valid frame arrived for TRR_FAILSAFE_MS.
 *
 * Rules:
 *  - any valid frame (joint targets, heartbeat, safe pose) restarts the failsafe timer;
 *  - a heartbeat changes nothing else: after a failsafe the hand stays in the safe pose until
 *    new joint targets arrive;
 *  - joint targets whose joint count differs from the configured one are rejected and do not
 *    restart the timer (a host with the wrong joint order must not keep the hand alive);
 *  - the hand starts in the safe pose.
 *
 * Protocol v2 adds freshness (see docs/protocol.md, "Stale frames"): every v2 message carries
 * the host's clock. The firmware keeps a baseline, the smallest (receive time - host clock)
 * seen, which follows the clocks' drift upward by at most 1 ms per TRR_DRIFT_PERIOD_MS of its
 * own time (TRR_DRIFT_MAX_MS per message); a message whose (receive time - host clock)
 * exceeds the baseline by more than TRR_STALE_MS is stale. Stale joint targets and
 * heartbeats are refused: they change nothing and do not restart the failsafe timer. A safe
 * pose is obeyed however old. Hello (0x04) and resync (0x05) never move the hand and never
 * restart the timer; resync sets the baseline from its own clock. Every v2 message is
 * answered (trr_servo_answer), v1 messages are not.
 */
#ifndef TRR_SERVO_H
#define TRR_SERVO_H

#include <stdint.h>

#include "trr_proto.h"

#ifdef __cplusplus
extern "C" {
#endif

#define TRR_FAILSAFE_MS 250u
#define TRR_PULSE_MIN_US 600u
#define TRR_PULSE_MAX_US 2400u
#define TRR_STALE_MS 200u          /* refuse v2 targets this much later than the baseline */
#define TRR_DRIFT_PERIOD_MS 100u   /* the baseline may rise 1 ms per this much time (1 %) */
#define TRR_DRIFT_MAX_MS 50u       /* ... and by at most this much per message */

/* One servo channel. Angles are the protocol's interior joint angles in centidegrees
 * (a straight finger is about 18000). The pulse is the line through the two calibration
 * points (cdeg_a, pulse_a_us) and (cdeg_b, pulse_b_us); swap them for a mirrored servo. */
typedef struct {
    int16_t min_cdeg;     /* the firmware's own joint limits */
    int16_t max_cdeg;
    int16_t safe_cdeg;    /* safe pose (open hand) */
    int16_t cdeg_a;
    int16_t cdeg_b;
    uint16_t pulse_a_us;
    uint16_t pulse_b_us;
} trr_joint_cfg_t;

typedef enum {
    TRR_SERVO_IGNORED = 0,   /* heartbeat: timer restarted, pose unchanged */
    TRR_SERVO_APPLIED = 1,   /* joint targets applied */
    TRR_SERVO_SAFE = 2,      /* safe pose commanded */
    TRR_SERVO_REJECTED = 3,  /* joint count mismatch */
    TRR_SERVO_STALE = 4,     /* v2 targets or heartbeat refused as stale: nothing changed */
    TRR_SERVO_CLOCK = 5      /* v2 hello or resync: clock baseline only */
} trr_servo_event_t;

typedef struct {
    const trr_joint_cfg_t *cfg;
    uint8_t n_joints;
    int16_t target_cdeg[TRR_MAX_JOINTS]; /* after the firmware's clamp */
    uint16_t pulse_us[TRR_MAX_JOINTS];
    uint32_t last_valid_ms;
    uint8_t in_safe_pose;
    uint8_t changed;           /* set when pulse_us changed; the caller clears it */
    uint32_t failsafe_count;   /* safe poses entered by timeout */
    uint32_t rejected_count;
    uint8_t tripped;           /* the safe pose was entered by the failsafe timeout */
    uint8_t fault;             /* set by the sketch (e.g. the servo driver stopped acking) */
    uint8_t have_base;         /* v2 clock baseline */
    uint32_t base_ms;          /* smallest (rx time - host clock), following drift */
    uint32_t base_at_ms;       /* rx time up to which drift was allowed for */
    uint32_t stale_count;      /* v2 messages refused as stale */
} trr_servo_t;

/* The default calibration: 15 joints in the bundle's order (thumb CMC, MCP, IP, then index,
 * middle, ring, pinky MCP, PIP, DIP), 180 deg (open) -> 600 us, 90 deg -> 2400 us. */
extern const trr_joint_cfg_t trr_default_joints[15];

/* Pulse width for an angle on one channel: clamp to the joint limits, map, clamp to
 * TRR_PULSE_MIN_US..TRR_PULSE_MAX_US. Rounds half away from zero. */
uint16_t trr_servo_pulse_for(const trr_joint_cfg_t *cfg, int16_t cdeg);

/* Start in the safe pose; the failsafe timer starts at now_ms. n_joints <= TRR_MAX_JOINTS. */
void trr_servo_init(trr_servo_t *s, const trr_joint_cfg_t *cfg, uint8_t n_joints,
                    uint32_t now_ms);

/* Apply a valid decoded message received at now_ms. */
trr_servo_event_t trr_servo_on_message(trr_servo_t *s, const trr_msg_t *msg, uint32_t now_ms);

/* Whether a v2 message with host clock host_ms received at now_ms is fresh; updates the
 * baseline (resync sets it). Called by trr_servo_on_message for v2 messages. */
int trr_servo_fresh(trr_servo_t *s, uint32_t host_ms, uint32_t now_ms, int resync);

/* The state a v2 answer reports: TRR_STATE_SAFE_POSE, _TRACKING, _FAILSAFE or _FAULT. */
uint8_t trr_servo_state(const trr_servo_t *s);

/* Encode the answer to msg (a v2 message) after trr_servo_on_message returned ev; no present
 * angles (hobby servos do not report them). Returns the frame length, 0 for a v1 message. */
size_t trr_servo_answer(const trr_servo_t *s, const trr_msg_t *msg, trr_servo_event_t ev,
                        uint8_t *dst, size_t cap);

/* Call often (every loop). Returns 1 when the failsafe just moved the hand to the safe pose.
 * Uses unsigned differences, so millis() wrap-around is harmless. */
int trr_servo_tick(trr_servo_t *s, uint32_t now_ms);

#ifdef __cplusplus
}
#endif

#endif /* TRR_SERVO_H */
