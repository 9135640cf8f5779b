/*
 * host_test.c - host harness for the firmware's parser and failsafe (not part of the sketch).
 *
 * Build:  gcc -std=c99 -Wall -Wextra -Werror -o host_test host_test.c trr_proto.c trr_servo.c
 *
 * Script mode (default) reads lines from stdin:
 *   T <ms>          set the simulated clock (milliseconds) and run the failsafe tick
 *   H <hex bytes>   feed bytes received at the current time (spaces optional)
 *   # ...           comment
 * Raw mode (--raw) feeds stdin's bytes as received, with the clock stopped.
 * --cobs-encode prints the COBS encoding of stdin (up to 4096 bytes) in hex and exits.
 * Options: --joints N (servo joints, default 15).
 *
 * Output, one event a line:
 *   MSG type=<t> seq=<s> n=<n> joints=<c0,c1,...>   a valid v1 frame (joints in centidegrees)
 *   MSG ... v=2 host=<ms>                           a valid v2 frame and its host clock
 *   ERR <kind>                                      a rejected frame (cobs, short, crc,
 *                                                   version, type, length, overflow)
 *   SAFE command | SAFE timeout t=<ms>              the hand went to its safe pose
 *   REJECT n=<n> expected=<m>                       joint targets with the wrong count
 *   STALE seq=<s>                                   v2 targets or heartbeat refused as stale
 *   PULSES <p0,p1,...>                              servo pulses (us) after a change
 *   ANSWER <hex>                                    the v2 answer sent back (wire bytes)
 *   STATS ok=<> bad=<> gaps=<> failsafe=<> rejected=<> stale=<>   at the end
 *
 * The whole file is skipped when the Arduino toolchain compiles the sketch folder.
 */
#ifndef ARDUINO

#include <ctype.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "trr_proto.h"
#include "trr_servo.h"

static void print_pulses(trr_servo_t *s)
{
    uint8_t i;
    if (!s->changed) {
        return;
    }
    s->changed = 0;
    printf("PULSES ");
    for (i = 0; i < s->n_joints; ++i) {
        printf(i ? ",%u" : "%u", (unsigned)s->pulse_us[i]);
    }
    printf("\n");
}

static void on_byte(trr_parser_t *p, trr_servo_t *s, uint8_t byte, uint32_t now_ms)
{
    trr_result_t r = trr_parser_feed(p, byte);
    trr_servo_event_t ev;
    uint8_t i;
    uint8_t answer[TRR_MAX_ANSWER_FRAME];
    size_t answer_len;
    if (r == TRR_NONE) {
        return;
    }
    if (r != TRR_OK) {
        printf("ERR %s\n", trr_result_name(r));
        return;
    }
    printf("MSG type=%u seq=%u n=%u joints=", (unsigned)p->msg.type, (unsigned)p->msg.seq,
           (unsigned)p->msg.n);
    for (i = 0; i < p->msg.n; ++i) {
        printf(i ? ",%d" : "%d", (int)p->msg.joints[i]);
    }
    if (p->msg.version == TRR_PROTOCOL_V2) {
        printf(" v=2 host=%lu", (unsigned long)p->msg.host_ms);
    }
    printf("\n");
    ev = trr_servo_on_message(s, &p->msg, now_ms);
    if (ev == TRR_SERVO_SAFE) {
        printf("SAFE command\n");
    } else if (ev == TRR_SERVO_REJECTED) {
        printf("REJECT n=%u expected=%u\n", (unsigned)p->msg.n, (unsigned)s->n_joints);
    } else if (ev == TRR_SERVO_STALE) {
        printf("STALE seq=%u\n", (unsigned)p->msg.seq);
    }
    print_pulses(s);
    answer_len = trr_servo_answer(s, &p->msg, ev, answer, sizeof(answer));
    if (answer_len > 0) {
        size_t k;
        printf("ANSWER ");
        for (k = 0; k < answer_len; ++k) {
            printf("%02x", (unsigned)answer[k]);
        }
        printf("\n");
    }
}

static int cobs_encode_stdin(void)
{
    static uint8_t src[4096];
    static uint8_t dst[4096 + 4096 / 254 + 2];
    size_t len = fread(src, 1, sizeof(src), stdin);
    size_t n = trr_cobs_encode(src, len, dst, sizeof(dst));
    size_t i;
    if (n == 0) {
        fprintf(stderr, "encoding failed\n");
        return 1;
    }
    for (i = 0; i < n; ++i) {
        printf("%02x", (unsigned)dst[i]);
    }
    printf("\n");
    return 0;
}

static int hex_value(int c)
{
    if (c >= '0' && c <= '9') {
        return c - '0';
    }
    c = tolower(c);
    if (c >= 'a' && c <= 'f') {
        return c - 'a' + 10;
    }
    return -1;
}

static int feed_hex(const char *text, trr_parser_t *p, trr_servo_t *s, uint32_t now_ms)
{
    int hi = -1;
    for (; *text; ++text) {
        int v;
        if (isspace((unsigned char)*text)) {
            continue;
        }
        v = hex_value((unsigned char)*text);
        if (v < 0) {
            fprintf(stderr, "bad hex digit '%c'\n", *text);
            return -1;
        }
        if (hi < 0) {
            hi = v;
        } else {
            on_byte(p, s, (uint8_t)(hi * 16 + v), now_ms);
            hi = -1;
        }
    }
    if (hi >= 0) {
        fprintf(stderr, "odd number of hex digits\n");
        return -1;
    }
    return 0;
}

int main(int argc, char **argv)
{
    static trr_parser_t parser;
    static trr_servo_t servo;
    static char line[8192];
    int raw = 0;
    long n_joints = 15;
    uint32_t now_ms = 0;
    int i;

    for (i = 1; i < argc; ++i) {
        if (strcmp(argv[i], "--raw") == 0) {
            raw = 1;
        } else if (strcmp(argv[i], "--cobs-encode") == 0) {
            return cobs_encode_stdin();
        } else if (strcmp(argv[i], "--joints") == 0 && i + 1 < argc) {
            n_joints = strtol(argv[++i], NULL, 10);
            if (n_joints < 1 || n_joints > 15) {
                fprintf(stderr, "--joints must be 1..15 (the default calibration has 15)\n");
                return 2;
            }
        } else {
            fprintf(stderr, "usage: %s [--raw | --cobs-encode] [--joints N] < input\n", argv[0]);
            return 2;
        }
    }
    trr_parser_init(&parser);
    trr_servo_init(&servo, trr_default_joints, (uint8_t)n_joints, now_ms);
    print_pulses(&servo);

    if (raw) {
        int c;
        while ((c = getchar()) != EOF) {
            on_byte(&parser, &servo, (uint8_t)c, now_ms);
        }
    } else {
        while (fgets(line, sizeof(line), stdin) != NULL) {
            char *text = line;
            while (isspace((unsigned char)*text)) {
                ++text;
            }
            if (*text == '\0' || *text == '#') {
                continue;
            }
            if (*text == 'T') {
                char *end = NULL;
                unsigned long t = strtoul(text + 1, &end, 10);
                if (end == text + 1) {
                    fprintf(stderr, "bad time line: %s", line);
                    return 2;
                }
                now_ms = (uint32_t)t;
                if (trr_servo_tick(&servo, now_ms)) {
                    printf("SAFE timeout t=%lu\n", (unsigned long)now_ms);
                    print_pulses(&servo);
                }
            } else if (*text == 'H') {
                if (feed_hex(text + 1, &parser, &servo, now_ms) != 0) {
                    return 2;
                }
            } else {
                fprintf(stderr, "unknown line: %s", line);
                return 2;
            }
        }
    }
    printf("STATS ok=%lu bad=%lu gaps=%lu failsafe=%lu rejected=%lu stale=%lu\n",
           (unsigned long)parser.frames_ok, (unsigned long)parser.bad_frames,
           (unsigned long)parser.seq_gaps, (unsigned long)servo.failsafe_count,
           (unsigned long)servo.rejected_count, (unsigned long)servo.stale_count);
    return 0;
}

#endif /* ARDUINO */
