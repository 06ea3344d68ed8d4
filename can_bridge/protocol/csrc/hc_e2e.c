/* AUTOSAR E2E Profiles 1 and 4, protect/check (hc_e2e.h). Written from the AUTOSAR E2E
 * Library specification; tests/test_fastcodec.py checks it against autosar-e2e. */
#include "hc_e2e.h"

/* CRC-8 SAE J1850 (polynomial 0x1D, MSB first): the register after shifting each
 * byte value through it. */
static const uint8_t crc8_table[256] = {
    0x00u, 0x1Du, 0x3Au, 0x27u, 0x74u, 0x69u, 0x4Eu, 0x53u, 0xE8u, 0xF5u, 0xD2u, 0xCFu,
    0x9Cu, 0x81u, 0xA6u, 0xBBu, 0xCDu, 0xD0u, 0xF7u, 0xEAu, 0xB9u, 0xA4u, 0x83u, 0x9Eu,
    0x25u, 0x38u, 0x1Fu, 0x02u, 0x51u, 0x4Cu, 0x6Bu, 0x76u, 0x87u, 0x9Au, 0xBDu, 0xA0u,
    0xF3u, 0xEEu, 0xC9u, 0xD4u, 0x6Fu, 0x72u, 0x55u, 0x48u, 0x1Bu, 0x06u, 0x21u, 0x3Cu,
    0x4Au, 0x57u, 0x70u, 0x6Du, 0x3Eu, 0x23u, 0x04u, 0x19u, 0xA2u, 0xBFu, 0x98u, 0x85u,
    0xD6u, 0xCBu, 0xECu, 0xF1u, 0x13u, 0x0Eu, 0x29u, 0x34u, 0x67u, 0x7Au, 0x5Du, 0x40u,
    0xFBu, 0xE6u, 0xC1u, 0xDCu, 0x8Fu, 0x92u, 0xB5u, 0xA8u, 0xDEu, 0xC3u, 0xE4u, 0xF9u,
    0xAAu, 0xB7u, 0x90u, 0x8Du, 0x36u, 0x2Bu, 0x0Cu, 0x11u, 0x42u, 0x5Fu, 0x78u, 0x65u,
    0x94u, 0x89u, 0xAEu, 0xB3u, 0xE0u, 0xFDu, 0xDAu, 0xC7u, 0x7Cu, 0x61u, 0x46u, 0x5Bu,
    0x08u, 0x15u, 0x32u, 0x2Fu, 0x59u, 0x44u, 0x63u, 0x7Eu, 0x2Du, 0x30u, 0x17u, 0x0Au,
    0xB1u, 0xACu, 0x8Bu, 0x96u, 0xC5u, 0xD8u, 0xFFu, 0xE2u, 0x26u, 0x3Bu, 0x1Cu, 0x01u,
    0x52u, 0x4Fu, 0x68u, 0x75u, 0xCEu, 0xD3u, 0xF4u, 0xE9u, 0xBAu, 0xA7u, 0x80u, 0x9Du,
    0xEBu, 0xF6u, 0xD1u, 0xCCu, 0x9Fu, 0x82u, 0xA5u, 0xB8u, 0x03u, 0x1Eu, 0x39u, 0x24u,
    0x77u, 0x6Au, 0x4Du, 0x50u, 0xA1u, 0xBCu, 0x9Bu, 0x86u, 0xD5u, 0xC8u, 0xEFu, 0xF2u,
    0x49u, 0x54u, 0x73u, 0x6Eu, 0x3Du, 0x20u, 0x07u, 0x1Au, 0x6Cu, 0x71u, 0x56u, 0x4Bu,
    0x18u, 0x05u, 0x22u, 0x3Fu, 0x84u, 0x99u, 0xBEu, 0xA3u, 0xF0u, 0xEDu, 0xCAu, 0xD7u,
    0x35u, 0x28u, 0x0Fu, 0x12u, 0x41u, 0x5Cu, 0x7Bu, 0x66u, 0xDDu, 0xC0u, 0xE7u, 0xFAu,
    0xA9u, 0xB4u, 0x93u, 0x8Eu, 0xF8u, 0xE5u, 0xC2u, 0xDFu, 0x8Cu, 0x91u, 0xB6u, 0xABu,
    0x10u, 0x0Du, 0x2Au, 0x37u, 0x64u, 0x79u, 0x5Eu, 0x43u, 0xB2u, 0xAFu, 0x88u, 0x95u,
    0xC6u, 0xDBu, 0xFCu, 0xE1u, 0x5Au, 0x47u, 0x60u, 0x7Du, 0x2Eu, 0x33u, 0x14u, 0x09u,
    0x7Fu, 0x62u, 0x45u, 0x58u, 0x0Bu, 0x16u, 0x31u, 0x2Cu, 0x97u, 0x8Au, 0xADu, 0xB0u,
    0xE3u, 0xFEu, 0xD9u, 0xC4u
};

/* The bare CRC register update: no start value, no final XOR. */
static uint8_t crc8_update(uint8_t crc, const uint8_t *data, size_t length)
{
    for (size_t i = 0; i < length; ++i) {
        crc = crc8_table[(uint8_t)(crc ^ data[i])];
    }
    return crc;
}

uint8_t hc_crc8_j1850(const uint8_t *data, size_t length, uint8_t start, int first_call)
{
    uint8_t crc = first_call ? 0xFFu : (uint8_t)(start ^ 0xFFu);
    return (uint8_t)(crc8_update(crc, data, length) ^ 0xFFu);
}

uint8_t hc_p01_crc(const uint8_t *frame, size_t length, uint16_t data_id)
{
    /* E2E_P01CalculateCRC, DATAID_BOTH: Crc_CalculateCRC8 over the data ID's low
     * byte (start 0xFF, not a first call), its high byte, then the data without
     * the CRC byte, each call chained on the last; the result XOR 0xFF. */
    uint8_t id[2] = {(uint8_t)(data_id & 0xFFu), (uint8_t)(data_id >> 8)};
    uint8_t crc = hc_crc8_j1850(&id[0], 1, 0xFFu, 0);
    crc = hc_crc8_j1850(&id[1], 1, crc, 0);
    if (length > 1) {
        crc = hc_crc8_j1850(frame + 1, length - 1, crc, 0);
    }
    return (uint8_t)(crc ^ 0xFFu);
}

void hc_p01_protect(uint8_t *frame, size_t length, uint16_t data_id)
{
    frame[0] = hc_p01_crc(frame, length, data_id);
}

int hc_p01_check(const uint8_t *frame, size_t length, uint16_t data_id)
{
    if (length < 2 || (frame[1] & 0x0Fu) == HC_P01_COUNTER_INVALID) {
        return 0;
    }
    return frame[0] == hc_p01_crc(frame, length, data_id);
}

/* ------------------------------------------------------------------ Profile 4 */

/* CRC-32P4 (polynomial 0xF4ACFB13, reflected: 0xC8DF352F), the register after
 * shifting a byte value through it, computed once on first use. */
static uint32_t crc32p4_table[256];
static int crc32p4_ready = 0;

static void crc32p4_init(void)
{
    for (uint32_t n = 0; n < 256u; ++n) {
        uint32_t reg = n;
        for (int bit = 0; bit < 8; ++bit) {
            reg = (reg & 1u) ? (reg >> 1) ^ 0xC8DF352Fu : reg >> 1;
        }
        crc32p4_table[n] = reg;
    }
    crc32p4_ready = 1;
}

static uint32_t crc32p4_update(uint32_t reg, const uint8_t *data, size_t length)
{
    for (size_t i = 0; i < length; ++i) {
        reg = crc32p4_table[(reg ^ data[i]) & 0xFFu] ^ (reg >> 8);
    }
    return reg;
}

uint32_t hc_p04_crc(const uint8_t *frame, size_t length)
{
    /* E2E_P04 CRC: Crc_CalculateCRC32P4 over the header's first 8 bytes (Length,
     * Counter, DataID; start 0xFFFFFFFF, first call), then chained over the data
     * after the CRC field; AUTOSAR's chaining reduces to one pass over both. */
    if (!crc32p4_ready) {
        crc32p4_init();
    }
    uint32_t reg = crc32p4_update(0xFFFFFFFFu, frame, HC_P04_CRC_OFFSET);
    reg = crc32p4_update(reg, frame + HC_P04_HEADER, length - HC_P04_HEADER);
    return reg ^ 0xFFFFFFFFu;
}

static void put_be(uint8_t *dst, uint32_t value, int bytes)
{
    for (int i = bytes - 1; i >= 0; --i) {
        dst[i] = (uint8_t)(value & 0xFFu);
        value >>= 8;
    }
}

static uint32_t get_be(const uint8_t *src, int bytes)
{
    uint32_t value = 0;
    for (int i = 0; i < bytes; ++i) {
        value = (value << 8) | src[i];
    }
    return value;
}

void hc_p04_protect(uint8_t *frame, size_t length, uint16_t data_id)
{
    put_be(frame, (uint32_t)length, 2);
    put_be(frame + 4, data_id, 4);
    put_be(frame + HC_P04_CRC_OFFSET, hc_p04_crc(frame, length), 4);
}

int hc_p04_check(const uint8_t *frame, size_t length, uint16_t data_id)
{
    if (length < HC_P04_HEADER || get_be(frame, 2) != length || get_be(frame + 4, 4) != data_id) {
        return 0;
    }
    return get_be(frame + HC_P04_CRC_OFFSET, 4) == hc_p04_crc(frame, length);
}

uint32_t hc_p04_counter(const uint8_t *frame)
{
    return get_be(frame + 2, 2);
}
