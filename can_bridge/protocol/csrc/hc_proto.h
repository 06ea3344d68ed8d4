/* The protobuf wire format of the trace's hot messages (can_bridge/trace/_proto.py has the
 * schemas): a /can/frames message (hilcan.CanFrame) and a flat record, written into an
 * hc_text buffer (hc_json.h) as the protobuf library serializes them: fields in number
 * order; in the proto3 messages (google.protobuf.Timestamp, hilcan.CanFrame) a zero or empty
 * field left out, in a proto2 record every field written when set
 * (https://protobuf.dev/programming-guides/encoding/). tests/test_trace_proto.py compares
 * these bytes with the library's. Included once, by hc_ccodec.c, after hc_json.h. */
#ifndef HC_PROTO_H
#define HC_PROTO_H

#include <stdint.h>
#include <string.h>

enum { HC_PB_VARINT = 0, HC_PB_I64 = 1, HC_PB_LEN = 2 };

static size_t hc_pb_varint_size(uint64_t v)
{
    size_t n = 1;
    while (v >= 0x80) {
        v >>= 7;
        n++;
    }
    return n;
}

static int hc_pb_varint(hc_text *t, uint64_t v)
{
    char b[10];
    size_t n = 0;
    while (v >= 0x80) {
        b[n++] = (char)((v & 0x7F) | 0x80);
        v >>= 7;
    }
    b[n++] = (char)v;
    return hc_text_add(t, b, n);
}

static int hc_pb_key(hc_text *t, uint32_t field, int wire)
{
    return hc_pb_varint(t, ((uint64_t)field << 3) | (uint64_t)wire);
}

/* Field 1, a google.protobuf.Timestamp (seconds 1, nanos 2). */
static int hc_pb_stamp(hc_text *t, uint64_t sec, uint64_t nsec)
{
    size_t len = (sec ? 1 + hc_pb_varint_size(sec) : 0) + (nsec ? 1 + hc_pb_varint_size(nsec) : 0);
    if (hc_pb_key(t, 1, HC_PB_LEN) < 0 || hc_pb_varint(t, len) < 0) {
        return -1;
    }
    if (sec && (hc_pb_key(t, 1, HC_PB_VARINT) < 0 || hc_pb_varint(t, sec) < 0)) {
        return -1;
    }
    if (nsec && (hc_pb_key(t, 2, HC_PB_VARINT) < 0 || hc_pb_varint(t, nsec) < 0)) {
        return -1;
    }
    return 0;
}

static int hc_pb_bytes(hc_text *t, uint32_t field, const void *data, size_t n)
{
    if (hc_pb_key(t, field, HC_PB_LEN) < 0 || hc_pb_varint(t, n) < 0) {
        return -1;
    }
    return hc_text_add(t, (const char *)data, n);
}

static int hc_pb_double(hc_text *t, uint32_t field, uint64_t bits)
{
    unsigned char b[8];
    for (int i = 0; i < 8; i++) {
        b[i] = (unsigned char)(bits >> (8 * i));
    }
    if (hc_pb_key(t, field, HC_PB_I64) < 0) {
        return -1;
    }
    return hc_text_add(t, (const char *)b, 8);
}

/* hilcan.CanFrame (proto3): timestamp 1, id 2, extended 3, dlc 4, data 5, direction 6,
 * node 7 (node: its UTF-8); a zero or empty field is not written. */
static int hc_pb_frame(hc_text *t, uint64_t sec, uint64_t nsec, uint32_t arb_id, int extended,
                       const unsigned char *data, size_t dlc, int tx, const char *node,
                       size_t node_n)
{
    if (hc_pb_stamp(t, sec, nsec) < 0) {
        return -1;
    }
    if (arb_id && (hc_pb_key(t, 2, HC_PB_VARINT) < 0 || hc_pb_varint(t, arb_id) < 0)) {
        return -1;
    }
    if (extended && (hc_pb_key(t, 3, HC_PB_VARINT) < 0 || hc_pb_varint(t, 1) < 0)) {
        return -1;
    }
    if (dlc && (hc_pb_key(t, 4, HC_PB_VARINT) < 0 || hc_pb_varint(t, dlc) < 0 ||
                hc_pb_bytes(t, 5, data, dlc) < 0)) {
        return -1;
    }
    if (hc_pb_bytes(t, 6, tx ? "tx" : "rx", 2) < 0) {
        return -1;
    }
    return node_n ? hc_pb_bytes(t, 7, node, node_n) : 0;
}

#endif
