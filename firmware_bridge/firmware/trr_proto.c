/*
 * trr_proto.c - hand wire protocol v1 and v2: CRC-16/CCITT-FALSE, COBS, payload checks, stream
 * parser, v2 answers.
 */
#include "trr_proto.h"

#include <string.h>

uint16_t trr_crc16(const uint8_t *data, size_t len)
{
    uint16_t crc = 0xFFFFu;
    size_t i;
    for (i = 0; i < len; ++i) {
        int bit;
        crc = (uint16_t)(crc ^ (uint16_t)((uint16_t)data[i] << 8));
        for (bit = 0; bit < 8; ++bit) {
            if (crc & 0x8000u) {
                crc = (uint16_t)((uint16_t)(crc << 1) ^ 0x1021u);
            } else {
                crc = (uint16_t)(crc << 1);
            }
        }
    }
    return crc;
}

size_t trr_cobs_encode(const uint8_t *src, size_t len, uint8_t *dst, size_t cap)
{
    size_t out = 1;      /* next write position */
    size_t code_pos = 0; /* where the current block's code byte goes */
    uint8_t code = 1;
    size_t i;
    if (cap == 0) {
        return 0;
    }
    for (i = 0; i < len; ++i) {
        if (src[i] == 0) {
            dst[code_pos] = code;
            code_pos = out;
            if (out >= cap) {
                return 0;
            }
            ++out;
            code = 1;
            continue;
        }
        if (out >= cap) {
            return 0;
        }
        dst[out++] = src[i];
        ++code;
        if (code == 0xFFu) {
            dst[code_pos] = code;
            code = 1;
            if (i + 1 < len) { /* start a new block only when data follows */
                code_pos = out;
                if (out >= cap) {
                    return 0;
                }
                ++out;
            } else {
                return out;
            }
        }
    }
    dst[code_pos] = code;
    return out;
}

int trr_cobs_decode(const uint8_t *src, size_t len, uint8_t *dst, size_t cap, size_t *out_len)
{
    size_t i = 0;
    size_t out = 0;
    if (len == 0) {
        return -1;
    }
    while (i < len) {
        uint8_t code = src[i];
        size_t end;
        size_t k;
        if (code == 0) {
            return -1;
        }
        end = i + code;
        if (end > len) {
            return -1; /* block runs past the frame */
        }
        for (k = i + 1; k < end; ++k) {
            if (src[k] == 0 || out >= cap) {
                return -1;
            }
            dst[out++] = src[k];
        }
        i = end;
        if (code != 0xFFu && i < len) {
            if (out >= cap) {
                return -1;
            }
            dst[out++] = 0;
        }
    }
    *out_len = out;
    return 0;
}

static uint16_t get_u16le(const uint8_t *p)
{
    return (uint16_t)((uint16_t)p[0] | (uint16_t)((uint16_t)p[1] << 8));
}

static uint32_t get_u32le(const uint8_t *p)
{
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) |
           ((uint32_t)p[3] << 24);
}

trr_result_t trr_decode_payload(const uint8_t *payload, size_t len, trr_msg_t *msg)
{
    uint8_t version;
    uint8_t type;
    uint8_t n;
    uint8_t i;
    size_t header;
    if (len < TRR_MIN_PAYLOAD) {
        return TRR_ERR_SHORT;
    }
    if (get_u16le(payload + len - TRR_CRC_SIZE) != trr_crc16(payload, len - TRR_CRC_SIZE)) {
        return TRR_ERR_CRC;
    }
    version = payload[0];
    if (version != TRR_PROTOCOL_VERSION && version != TRR_PROTOCOL_V2) {
        return TRR_ERR_VERSION;
    }
    type = payload[1];
    if (type != TRR_MSG_JOINT_TARGETS && type != TRR_MSG_HEARTBEAT && type != TRR_MSG_SAFE_POSE &&
        !(version == TRR_PROTOCOL_V2 && (type == TRR_MSG_HELLO || type == TRR_MSG_RESYNC))) {
        return TRR_ERR_TYPE;
    }
    header = version == TRR_PROTOCOL_V2 ? TRR_HEADER_SIZE_V2 : TRR_HEADER_SIZE;
    if (len < header + TRR_CRC_SIZE) {
        return TRR_ERR_LENGTH;
    }
    n = payload[header - 1u];
    if (len != header + 2u * (size_t)n + TRR_CRC_SIZE) {
        return TRR_ERR_LENGTH;
    }
    if (type != TRR_MSG_JOINT_TARGETS && n != 0) {
        return TRR_ERR_LENGTH;
    }
#if TRR_MAX_JOINTS < 255
    if (n > TRR_MAX_JOINTS) {
        return TRR_ERR_LENGTH; /* cannot pass the length check above; kept as a guard */
    }
#endif
    msg->version = version;
    msg->type = type;
    msg->seq = get_u16le(payload + 2);
    msg->host_ms = version == TRR_PROTOCOL_V2 ? get_u32le(payload + 4) : 0u;
    msg->n = n;
    for (i = 0; i < n; ++i) {
        msg->joints[i] = (int16_t)get_u16le(payload + header + 2u * i);
    }
    return TRR_OK;
}

size_t trr_encode_answer(uint16_t seq, uint8_t result, uint8_t state, const int16_t *present,
                         uint8_t n, uint8_t *dst, size_t cap)
{
    uint8_t body[TRR_MAX_ANSWER];
    size_t len = TRR_ANSWER_HEADER_SIZE + 2u * (size_t)n;
    size_t out;
    uint16_t crc;
    uint8_t i;
#if TRR_MAX_JOINTS < 255
    if (n > TRR_MAX_JOINTS) {
        return 0;
    }
#endif
    body[0] = TRR_PROTOCOL_V2;
    body[1] = TRR_MSG_ANSWER;
    body[2] = (uint8_t)(seq & 0xFFu);
    body[3] = (uint8_t)(seq >> 8);
    body[4] = result;
    body[5] = state;
    body[6] = n;
    for (i = 0; i < n; ++i) {
        uint16_t v = (uint16_t)present[i];
        body[TRR_ANSWER_HEADER_SIZE + 2u * i] = (uint8_t)(v & 0xFFu);
        body[TRR_ANSWER_HEADER_SIZE + 2u * i + 1u] = (uint8_t)(v >> 8);
    }
    crc = trr_crc16(body, len);
    body[len++] = (uint8_t)(crc & 0xFFu);
    body[len++] = (uint8_t)(crc >> 8);
    if (cap < 1u) {
        return 0;
    }
    out = trr_cobs_encode(body, len, dst, cap - 1u);
    if (out == 0) {
        return 0;
    }
    dst[out++] = 0;
    return out;
}

void trr_parser_init(trr_parser_t *p)
{
    memset(p, 0, sizeof(*p));
}

static trr_result_t finish_frame(trr_parser_t *p)
{
    size_t plen = 0;
    trr_result_t r;
    if (p->overflow) {
        p->overflow = 0;
        p->len = 0;
        ++p->bad_frames;
        return TRR_ERR_OVERFLOW;
    }
    if (p->len == 0) {
        return TRR_NONE; /* empty frame: a lone delimiter used to flush */
    }
    if (trr_cobs_decode(p->buf, p->len, p->payload, sizeof(p->payload), &plen) != 0) {
        r = TRR_ERR_COBS;
    } else {
        r = trr_decode_payload(p->payload, plen, &p->msg);
    }
    p->len = 0;
    if (r != TRR_OK) {
        ++p->bad_frames;
        return r;
    }
    ++p->frames_ok;
    if (p->have_seq && p->msg.seq != (uint16_t)(p->last_seq + 1u)) {
        ++p->seq_gaps;
    }
    p->last_seq = p->msg.seq;
    p->have_seq = 1;
    return TRR_OK;
}

trr_result_t trr_parser_feed(trr_parser_t *p, uint8_t byte)
{
    if (byte == 0) {
        return finish_frame(p);
    }
    if (p->overflow) {
        return TRR_NONE;
    }
    if (p->len >= sizeof(p->buf)) {
        p->overflow = 1; /* drop everything up to the next delimiter */
        p->len = 0;
        return TRR_NONE;
    }
    p->buf[p->len++] = byte;
    return TRR_NONE;
}

const char *trr_result_name(trr_result_t r)
{
    switch (r) {
    case TRR_NONE:
        return "none";
    case TRR_OK:
        return "ok";
    case TRR_ERR_COBS:
        return "cobs";
    case TRR_ERR_SHORT:
        return "short";
    case TRR_ERR_CRC:
        return "crc";
    case TRR_ERR_VERSION:
        return "version";
    case TRR_ERR_TYPE:
        return "type";
    case TRR_ERR_LENGTH:
        return "length";
    case TRR_ERR_OVERFLOW:
        return "overflow";
    }
    return "unknown";
}
