/* AUTOSAR E2E Profile 1 for hilcan's layout: CRC in byte 0, alive counter in the
 * low nibble of byte 1, the 16-bit data ID folded in (E2E_P01_DATAID_BOTH); and
 * Profile 4 (below). */
#ifndef HC_E2E_H
#define HC_E2E_H

#include <stddef.h>
#include <stdint.h>

/* Profile 1 counts 0..14; 15 is invalid. */
#define HC_P01_COUNTER_INVALID 15u

/* CRC-8 SAE J1850 (polynomial 0x1D) as AUTOSAR's Crc_CalculateCRC8 computes it:
 * start value 0xFF on the first call, else `start` XOR 0xFF; result XOR 0xFF. */
uint8_t hc_crc8_j1850(const uint8_t *data, size_t length, uint8_t start, int first_call);

/* The Profile 1 CRC of a frame of `length` bytes (byte 0, the CRC itself, excluded). */
uint8_t hc_p01_crc(const uint8_t *frame, size_t length, uint16_t data_id);

/* Write the CRC into byte 0 (the counter is already in place). */
void hc_p01_protect(uint8_t *frame, size_t length, uint16_t data_id);

/* 1 when the counter is valid (0..14) and the CRC matches, else 0. */
int hc_p01_check(const uint8_t *frame, size_t length, uint16_t data_id);

/* AUTOSAR E2E Profile 4 at offset 0: Length (16 bits), Counter (16), DataID (32),
 * CRC-32P4 (32), big-endian; the CRC covers everything but itself. */
#define HC_P04_HEADER 12u
#define HC_P04_CRC_OFFSET 8u
#define HC_P04_COUNTER_MODULUS 65536L

/* The Profile 4 CRC of a frame of `length` >= 12 bytes. */
uint32_t hc_p04_crc(const uint8_t *frame, size_t length);

/* Write Length, DataID and the CRC (the counter is already in place). */
void hc_p04_protect(uint8_t *frame, size_t length, uint16_t data_id);

/* 1 when Length, DataID and CRC match, else 0. */
int hc_p04_check(const uint8_t *frame, size_t length, uint16_t data_id);

/* The frame's alive counter. */
uint32_t hc_p04_counter(const uint8_t *frame);

#endif
