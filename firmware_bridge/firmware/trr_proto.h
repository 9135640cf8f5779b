/*
 * trr_proto.h - hand wire protocol v1 and v2 ("framed serial"): CRC, COBS, a streaming parser
 * and the v2 answer encoder.
 *
 * Plain C99, no allocation, no Arduino dependency: the same file builds into the sketch and
 * into the host test harness (host_test.c).
 *
 * Frame on the wire: COBS(payload) followed by one 0x00. Payload, little-endian:
 *   v1: [0] version = 1   [1] type   [2..3] sequence number (uint16)   [4] n joints
 *       [5 .. 4+2n] n x int16 centidegrees   [last 2] CRC-16/CCITT-FALSE of the bytes before it
 *   v2: [0] version = 2   [1] type   [2..3] seq   [4..7] host clock (uint32 ms)   [8] n
 *       [9 .. 8+2n] joints   [last 2] CRC; types 0x01-0x03 as v1, 0x04 hello, 0x05 resync
 *   v2 answer (hand to host): [0] 2   [1] 0x81   [2..3] seq answered   [4] result
 *       [5] state   [6] n present   [7 .. 6+2n] present angles   [last 2] CRC
 *
 * Checks, in this order (the Python decoder uses the same order): COBS, minimum length,
 * CRC, version, type, length.
 */
#ifndef TRR_PROTO_H
#define TRR_PROTO_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define TRR_PROTOCOL_VERSION 1u
#define TRR_MSG_JOINT_TARGETS 0x01u
#define TRR_MSG_HEARTBEAT 0x02u
#define TRR_MSG_SAFE_POSE 0x03u
#define TRR_PROTOCOL_V2 2u
#define TRR_MSG_HELLO 0x04u  /* v2: probe and clock keep-alive, no effect on the pose */
#define TRR_MSG_RESYNC 0x05u /* v2: take this message's clock as the new baseline */
#define TRR_MSG_ANSWER 0x81u /* v2: hand to host */

#define TRR_RESULT_ACCEPTED 0u
#define TRR_RESULT_STALE 1u
#define TRR_RESULT_REJECTED 2u
#define TRR_STATE_SAFE_POSE 0u
#define TRR_STATE_TRACKING 1u
#define TRR_STATE_FAILSAFE 2u
#define TRR_STATE_FAULT 3u

/* Largest joint count this build accepts; longer frames are dropped as overflow. */
#ifndef TRR_MAX_JOINTS
#define TRR_MAX_JOINTS 16u
#endif
#if TRR_MAX_JOINTS < 1 || TRR_MAX_JOINTS > 255
#error "TRR_MAX_JOINTS must be 1..255 (n is one byte)"
#endif

#define TRR_HEADER_SIZE 5u
#define TRR_CRC_SIZE 2u
#define TRR_HEADER_SIZE_V2 9u
#define TRR_ANSWER_HEADER_SIZE 7u
#define TRR_MIN_PAYLOAD (TRR_HEADER_SIZE + TRR_CRC_SIZE)
#define TRR_MAX_PAYLOAD (TRR_HEADER_SIZE_V2 + 2u * TRR_MAX_JOINTS + TRR_CRC_SIZE)
#define TRR_MAX_ANSWER (TRR_ANSWER_HEADER_SIZE + 2u * TRR_MAX_JOINTS + TRR_CRC_SIZE)
/* An encoded answer with its delimiter fits this many bytes. */
#define TRR_MAX_ANSWER_FRAME (TRR_MAX_ANSWER + 2u + TRR_MAX_ANSWER / 254u)
/* COBS adds one code byte per started block of 254 bytes. */
#define TRR_MAX_FRAME (TRR_MAX_PAYLOAD + 1u + TRR_MAX_PAYLOAD / 254u)

typedef enum {
    TRR_NONE = 0,     /* byte consumed, no frame ended */
    TRR_OK = 1,       /* a valid message is in parser->msg */
    TRR_ERR_COBS,     /* bad COBS block structure */
    TRR_ERR_SHORT,    /* payload shorter than header + CRC */
    TRR_ERR_CRC,      /* CRC mismatch */
    TRR_ERR_VERSION,  /* version not 1 or 2 */
    TRR_ERR_TYPE,     /* unknown message type */
    TRR_ERR_LENGTH,   /* size does not match n, or n != 0 for heartbeat / safe pose */
    TRR_ERR_OVERFLOW  /* more than TRR_MAX_FRAME bytes before the delimiter */
} trr_result_t;

typedef struct {
    uint8_t version;  /* 1 or 2 */
    uint8_t type;
    uint16_t seq;
    uint32_t host_ms; /* v2: the host's clock when it sent the message; 0 in v1 */
    uint8_t n;
    int16_t joints[TRR_MAX_JOINTS]; /* centidegrees, the first n are valid */
} trr_msg_t;

typedef struct {
    uint8_t buf[TRR_MAX_FRAME];
    uint8_t payload[TRR_MAX_FRAME];
    size_t len;
    uint8_t overflow;
    uint8_t have_seq;
    uint16_t last_seq;
    trr_msg_t msg;
    uint32_t frames_ok;
    uint32_t bad_frames;
    uint32_t seq_gaps; /* messages whose seq was not the previous one + 1 (mod 65536) */
} trr_parser_t;

/* CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, xorout 0. */
uint16_t trr_crc16(const uint8_t *data, size_t len);

/* COBS-encode len bytes into dst (no delimiter). Returns the encoded length, 0 if cap is
 * too small. */
size_t trr_cobs_encode(const uint8_t *src, size_t len, uint8_t *dst, size_t cap);

/* Decode one COBS frame (no delimiter). Returns 0 and sets *out_len, or -1 on bad COBS or
 * when cap is too small. */
int trr_cobs_decode(const uint8_t *src, size_t len, uint8_t *dst, size_t cap, size_t *out_len);

/* Check and decode a raw payload (v1 or v2) into *msg. */
trr_result_t trr_decode_payload(const uint8_t *payload, size_t len, trr_msg_t *msg);

void trr_parser_init(trr_parser_t *p);

/* Feed one received byte. On TRR_OK the message is in p->msg until the next call.
 * Empty frames (0x00 0x00) are ignored and return TRR_NONE. */
trr_result_t trr_parser_feed(trr_parser_t *p, uint8_t byte);

/* Encode a v2 answer to seq (result, state, n present angles, n may be 0) as it goes on the
 * wire, delimiter included. Returns the length, 0 if cap is too small or n too large. */
size_t trr_encode_answer(uint16_t seq, uint8_t result, uint8_t state, const int16_t *present,
                         uint8_t n, uint8_t *dst, size_t cap);

/* Short name of a result: "ok", "cobs", "short", "crc", "version", "type", "length",
 * "overflow", "none". */
const char *trr_result_name(trr_result_t r);

#ifdef __cplusplus
}
#endif

#endif /* TRR_PROTO_H */
