/* sha256.h -- SHA-256 (FIPS 180-4) and HMAC-SHA256 (RFC 2104), written for the reference firmware.
 *
 * MAVLink 2 signing needs plain SHA-256 (the signature is the first 48 bits of
 * SHA-256(key | header | payload | CRC | link id | timestamp), not an HMAC); authenticated CAN
 * and the CAN key derivation need HMAC-SHA256.  Small and portable: no tables beyond the 64
 * round constants, no dynamic memory, any endianness.
 */
#ifndef SWARM_SHA256_H
#define SWARM_SHA256_H

#include <stddef.h>
#include <stdint.h>

#define SWARM_SHA256_BYTES 32
#define SWARM_SHA256_BLOCK_BYTES 64

typedef struct {
    uint32_t state[8];
    uint64_t length_bytes; /* message bytes hashed so far */
    uint8_t block[SWARM_SHA256_BLOCK_BYTES];
    size_t used; /* bytes waiting in block */
} swarm_sha256_t;

void swarm_sha256_init(swarm_sha256_t *ctx);
void swarm_sha256_update(swarm_sha256_t *ctx, const void *data, size_t n);
void swarm_sha256_final(swarm_sha256_t *ctx, uint8_t digest[SWARM_SHA256_BYTES]);
void swarm_sha256(const void *data, size_t n, uint8_t digest[SWARM_SHA256_BYTES]);

/* HMAC-SHA256 over the concatenation of up to `parts` buffers (the CAN MAC covers several). */
typedef struct {
    const void *data;
    size_t n;
} swarm_bytes_t;

void swarm_hmac_sha256(const uint8_t *key, size_t key_n, const swarm_bytes_t *parts, size_t n_parts,
                       uint8_t mac[SWARM_SHA256_BYTES]);

/* Constant-time comparison: 1 if equal (time independent of where they differ). */
int swarm_equal_ct(const uint8_t *a, const uint8_t *b, size_t n);

#endif /* SWARM_SHA256_H */
