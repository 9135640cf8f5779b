/*
 * trr_servo.c - joint-to-pulse mapping and failsafe (see trr_servo.h for the rules).
 */
#include "trr_servo.h"

#define OPEN 18000
#define FLEXED 9000
#define FINGER {FLEXED, OPEN, OPEN, OPEN, FLEXED, 600u, 2400u}
#define THUMB_CMC {10000, OPEN, OPEN, OPEN, 10000, 600u, 2400u}

const trr_joint_cfg_t trr_default_joints[15] = {
    THUMB_CMC, FINGER, FINGER, /* thumb CMC, MCP, IP */
    FINGER, FINGER, FINGER,    /* index */
    FINGER, FINGER, FINGER,    /* middle */
    FINGER, FINGER, FINGER,    /* ring */
    FINGER, FINGER, FINGER,    /* pinky */
};

static int32_t div_round(int32_t num, int32_t den)
{
    /* den > 0 here; round half away from zero */
    if (num >= 0) {
        return (num + den / 2) / den;
    }
    return -((-num + den / 2) / den);
}

uint16_t trr_servo_pulse_for(const trr_joint_cfg_t *cfg, int16_t cdeg)
{
    int32_t a = cdeg;
    int32_t pulse;
    int32_t span = (int32_t)cfg->cdeg_b - (int32_t)cfg->cdeg_a;
    if (a < cfg->min_cdeg) {
        a = cfg->min_cdeg;
    }
    if (a > cfg->max_cdeg) {
        a = cfg->max_cdeg;
    }
    if (span == 0) {
        pulse = cfg->pulse_a_us;
    } else {
        int32_t num = (a - cfg->cdeg_a) * ((int32_t)cfg->pulse_b_us - (int32_t)cfg->pulse_a_us);
        if (span < 0) {
            span = -span;
            num = -num;
        }
        pulse = (int32_t)cfg->pulse_a_us + div_round(num, span);
    }
    if (pulse < (int32_t)TRR_PULSE_MIN_US) {
        pulse = TRR_PULSE_MIN_US;
    }
    if (pulse > (int32_t)TRR_PULSE_MAX_US) {
        pulse = TRR_PULSE_MAX_US;
    }
    return (uint16_t)pulse;
}

static int16_t clamp_cdeg(const trr_joint_cfg_t *cfg, int16_t cdeg)
{
    if (cdeg < cfg->min_cdeg) {
        return cfg->min_cdeg;
    }
    if (cdeg > cfg->max_cdeg) {
        return cfg->max_cdeg;
    }
    return cdeg;
}

static void set_joint(trr_servo_t *s, uint8_t i, int16_t cdeg)
{
    uint16_t pulse;
    s->target_cdeg[i] = clamp_cdeg(&s->cfg[i], cdeg);
    pulse = trr_servo_pulse_for(&s->cfg[i], s->target_cdeg[i]);
    if (pulse != s->pulse_us[i]) {
        s->pulse_us[i] = pulse;
        s->changed = 1;
    }
}

static void go_safe(trr_servo_t *s)
{
    uint8_t i;
    for (i = 0; i < s->n_joints; ++i) {
        set_joint(s, i, s->cfg[i].safe_cdeg);
    }
    s->in_safe_pose = 1;
    s->tripped = 0;
}

void trr_servo_init(trr_servo_t *s, const trr_joint_cfg_t *cfg, uint8_t n_joints,
                    uint32_t now_ms)
{
    uint8_t i;
#if TRR_MAX_JOINTS < 255
    if (n_joints > TRR_MAX_JOINTS) {
        n_joints = (uint8_t)TRR_MAX_JOINTS;
    }
#endif
    s->cfg = cfg;
    s->n_joints = n_joints;
    for (i = 0; i < TRR_MAX_JOINTS; ++i) {
        s->target_cdeg[i] = 0;
        s->pulse_us[i] = 0;
    }
    s->last_valid_ms = now_ms;
    s->failsafe_count = 0;
    s->rejected_count = 0;
    s->changed = 0;
    s->fault = 0;
    s->have_base = 0;
    s->base_ms = 0;
    s->base_at_ms = now_ms;
    s->stale_count = 0;
    go_safe(s);
    s->changed = 1;
}

int trr_servo_fresh(trr_servo_t *s, uint32_t host_ms, uint32_t now_ms, int resync)
{
    uint32_t d = now_ms - host_ms; /* modular: both clocks may wrap */
    int32_t excess;
    uint32_t steps;
    if (!s->have_base || resync) {
        s->have_base = 1;
        s->base_ms = d;
        s->base_at_ms = now_ms;
        return 1;
    }
    excess = (int32_t)(d - s->base_ms);
    if (excess <= 0) { /* the quickest message so far: the new baseline */
        s->base_ms = d;
        s->base_at_ms = now_ms;
        return 1;
    }
    /* follow a hand clock that runs faster than the host's, slowly */
    steps = (uint32_t)(now_ms - s->base_at_ms) / TRR_DRIFT_PERIOD_MS;
    if (steps > 0) {
        uint32_t rise = steps < TRR_DRIFT_MAX_MS ? steps : TRR_DRIFT_MAX_MS;
        if (rise > (uint32_t)excess) {
            rise = (uint32_t)excess;
        }
        s->base_ms += rise;
        s->base_at_ms += steps * TRR_DRIFT_PERIOD_MS;
        excess -= (int32_t)rise;
    }
    return excess <= (int32_t)TRR_STALE_MS;
}

uint8_t trr_servo_state(const trr_servo_t *s)
{
    if (s->fault) {
        return TRR_STATE_FAULT;
    }
    if (!s->in_safe_pose) {
        return TRR_STATE_TRACKING;
    }
    return s->tripped ? TRR_STATE_FAILSAFE : TRR_STATE_SAFE_POSE;
}

size_t trr_servo_answer(const trr_servo_t *s, const trr_msg_t *msg, trr_servo_event_t ev,
                        uint8_t *dst, size_t cap)
{
    uint8_t result = TRR_RESULT_ACCEPTED;
    if (msg->version != TRR_PROTOCOL_V2) {
        return 0;
    }
    if (ev == TRR_SERVO_STALE) {
        result = TRR_RESULT_STALE;
    } else if (ev == TRR_SERVO_REJECTED) {
        result = TRR_RESULT_REJECTED;
    }
    return trr_encode_answer(msg->seq, result, trr_servo_state(s), NULL, 0, dst, cap);
}

trr_servo_event_t trr_servo_on_message(trr_servo_t *s, const trr_msg_t *msg, uint32_t now_ms)
{
    uint8_t i;
    if (msg->version == TRR_PROTOCOL_V2) {
        int fresh = trr_servo_fresh(s, msg->host_ms, now_ms, msg->type == TRR_MSG_RESYNC);
        if (msg->type == TRR_MSG_HELLO || msg->type == TRR_MSG_RESYNC) {
            return TRR_SERVO_CLOCK;
        }
        if (!fresh && msg->type != TRR_MSG_SAFE_POSE) {
            ++s->stale_count;
            return TRR_SERVO_STALE;
        }
    }
    switch (msg->type) {
    case TRR_MSG_JOINT_TARGETS:
        if (msg->n != s->n_joints) {
            ++s->rejected_count;
            return TRR_SERVO_REJECTED;
        }
        s->last_valid_ms = now_ms;
        for (i = 0; i < s->n_joints; ++i) {
            set_joint(s, i, msg->joints[i]);
        }
        s->in_safe_pose = 0;
        return TRR_SERVO_APPLIED;
    case TRR_MSG_SAFE_POSE:
        s->last_valid_ms = now_ms;
        go_safe(s);
        return TRR_SERVO_SAFE;
    default: /* heartbeat */
        s->last_valid_ms = now_ms;
        return TRR_SERVO_IGNORED;
    }
}

int trr_servo_tick(trr_servo_t *s, uint32_t now_ms)
{
    if (s->in_safe_pose) {
        return 0;
    }
    if ((uint32_t)(now_ms - s->last_valid_ms) >= TRR_FAILSAFE_MS) {
        go_safe(s);
        s->tripped = 1;
        ++s->failsafe_count;
        return 1;
    }
    return 0;
}
