/* sha256.c -- SHA-256 per FIPS 180-4 section 6.2, HMAC per RFC 2104.  See sha256.h. */
#include "sha256.h"

#include <string.h>

/* FIPS 180-4 4.2.2: the first 32 bits of the fractional parts of the cube roots of the first 64 primes */
static const uint32_t K[64] = {
    0x428a2f98u, 0x71374491u, 0xb5c0fbcfu, 0xe9b5dba5u, 0x3956c25bu, 0x59f111f1u, 0x923f82a4u, 0xab1c5ed5u,
    0xd807aa98u, 0x12835b01u, 0x243185beu, 0x550c7dc3u, 0x72be5d74u, 0x80deb1feu, 0x9bdc06a7u, 0xc19bf174u,
    0xe49b69c1u, 0xefbe4786u, 0x0fc19dc6u, 0x240ca1ccu, 0x2de92c6fu, 0x4a7484aau, 0x5cb0a9dcu, 0x76f988dau,
    0x983e5152u, 0xa831c66du, 0xb00327c8u, 0xbf597fc7u, 0xc6e00bf3u, 0xd5a79147u, 0x06ca6351u, 0x14292967u,
    0x27b70a85u, 0x2e1b2138u, 0x4d2c6dfcu, 0x53380d13u, 0x650a7354u, 0x766a0abbu, 0x81c2c92eu, 0x92722c85u,
    0xa2bfe8a1u, 0xa81a664bu, 0xc24b8b70u, 0xc76c51a3u, 0xd192e819u, 0xd6990624u, 0xf40e3585u, 0x106aa070u,
    0x19a4c116u, 0x1e376c08u, 0x2748774cu, 0x34b0bcb5u, 0x391c0cb3u, 0x4ed8aa4au, 0x5b9cca4fu, 0x682e6ff3u,
    0x748f82eeu, 0x78a5636fu, 0x84c87814u, 0x8cc70208u, 0x90befffau, 0xa4506cebu, 0xbef9a3f7u, 0xc67178f2u,
};

/* FIPS 180-4 5.3.3: the first 32 bits of the fractional parts of the square roots of the first 8 primes */
static const uint32_t H0[8] = {
    0x6a09e667u, 0xbb67ae85u, 0x3c6ef372u, 0xa54ff53au, 0x510e527fu, 0x9b05688cu, 0x1f83d9abu, 0x5be0cd19u,
};

static uint32_t rotr(uint32_t x, unsigned n) { return (x >> n) | (x << (32u - n)); }

/* FIPS 180-4 4.1.2 */
#define CH(x, y, z) (((x) & (y)) ^ (~(x) & (z)))
#define MAJ(x, y, z) (((x) & (y)) ^ ((x) & (z)) ^ ((y) & (z)))
#define BSIG0(x) (rotr((x), 2) ^ rotr((x), 13) ^ rotr((x), 22))
#define BSIG1(x) (rotr((x), 6) ^ rotr((x), 11) ^ rotr((x), 25))
#define SSIG0(x) (rotr((x), 7) ^ rotr((x), 18) ^ ((x) >> 3))
#define SSIG1(x) (rotr((x), 17) ^ rotr((x), 19) ^ ((x) >> 10))

static void compress(uint32_t state[8], const uint8_t block[64])
{
    uint32_t w[64];
    uint32_t a, b, c, d, e, f, g, h;
    unsigned t;
    for (t = 0; t < 16; t++) {
        w[t] = ((uint32_t)block[4 * t] << 24) | ((uint32_t)block[4 * t + 1] << 16) |
               ((uint32_t)block[4 * t + 2] << 8) | (uint32_t)block[4 * t + 3];
    }
    for (t = 16; t < 64; t++) {
        w[t] = SSIG1(w[t - 2]) + w[t - 7] + SSIG0(w[t - 15]) + w[t - 16];
    }
    a = state[0]; b = state[1]; c = state[2]; d = state[3];
    e = state[4]; f = state[5]; g = state[6]; h = state[7];
    for (t = 0; t < 64; t++) {
        uint32_t t1 = h + BSIG1(e) + CH(e, f, g) + K[t] + w[t];
        uint32_t t2 = BSIG0(a) + MAJ(a, b, c);
        h = g; g = f; f = e; e = d + t1;
        d = c; c = b; b = a; a = t1 + t2;
    }
    state[0] += a; state[1] += b; state[2] += c; state[3] += d;
    state[4] += e; state[5] += f; state[6] += g; state[7] += h;
}

void swarm_sha256_init(swarm_sha256_t *ctx)
{
    memcpy(ctx->state, H0, sizeof H0);
    ctx->length_bytes = 0;
    ctx->used = 0;
}

void swarm_sha256_update(swarm_sha256_t *ctx, const void *data, size_t n)
{
    const uint8_t *p = (const uint8_t *)data;
    ctx->length_bytes += n;
    while (n > 0) {
        size_t take = SWARM_SHA256_BLOCK_BYTES - ctx->used;
        if (take > n) {
            take = n;
        }
        memcpy(ctx->block + ctx->used, p, take);
        ctx->used += take;
        p += take;
        n -= take;
        if (ctx->used == SWARM_SHA256_BLOCK_BYTES) {
            compress(ctx->state, ctx->block);
            ctx->used = 0;
        }
    }
}

void swarm_sha256_final(swarm_sha256_t *ctx, uint8_t digest[SWARM_SHA256_BYTES])
{
    /* FIPS 180-4 5.1.1: a 1 bit, zeros to 56 mod 64 bytes, the length in bits, big-endian */
    uint64_t bits = ctx->length_bytes * 8u;
    unsigned k;
    ctx->block[ctx->used++] = 0x80u;
    if (ctx->used > 56) {
        memset(ctx->block + ctx->used, 0, SWARM_SHA256_BLOCK_BYTES - ctx->used);
        compress(ctx->state, ctx->block);
        ctx->used = 0;
    }
    memset(ctx->block + ctx->used, 0, 56 - ctx->used);
    for (k = 0; k < 8; k++) {
        ctx->block[56 + k] = (uint8_t)(bits >> (56 - 8 * k));
    }
    compress(ctx->state, ctx->block);
    for (k = 0; k < 8; k++) {
        digest[4 * k] = (uint8_t)(ctx->state[k] >> 24);
        digest[4 * k + 1] = (uint8_t)(ctx->state[k] >> 16);
        digest[4 * k + 2] = (uint8_t)(ctx->state[k] >> 8);
        digest[4 * k + 3] = (uint8_t)ctx->state[k];
    }
    memset(ctx, 0, sizeof *ctx); /* no key material left behind */
}

void swarm_sha256(const void *data, size_t n, uint8_t digest[SWARM_SHA256_BYTES])
{
    swarm_sha256_t ctx;
    swarm_sha256_init(&ctx);
    swarm_sha256_update(&ctx, data, n);
    swarm_sha256_final(&ctx, digest);
}

void swarm_hmac_sha256(const uint8_t *key, size_t key_n, const swarm_bytes_t *parts, size_t n_parts,
                       uint8_t mac[SWARM_SHA256_BYTES])
{
    /* RFC 2104: H(K ^ opad | H(K ^ ipad | text)); a key longer than a block is hashed first */
    uint8_t k0[SWARM_SHA256_BLOCK_BYTES];
    uint8_t pad[SWARM_SHA256_BLOCK_BYTES];
    uint8_t inner[SWARM_SHA256_BYTES];
    swarm_sha256_t ctx;
    size_t i;
    memset(k0, 0, sizeof k0);
    if (key_n > SWARM_SHA256_BLOCK_BYTES) {
        swarm_sha256(key, key_n, k0);
    } else if (key_n > 0) {
        memcpy(k0, key, key_n);
    }
    for (i = 0; i < sizeof pad; i++) {
        pad[i] = (uint8_t)(k0[i] ^ 0x36u);
    }
    swarm_sha256_init(&ctx);
    swarm_sha256_update(&ctx, pad, sizeof pad);
    for (i = 0; i < n_parts; i++) {
        swarm_sha256_update(&ctx, parts[i].data, parts[i].n);
    }
    swarm_sha256_final(&ctx, inner);
    for (i = 0; i < sizeof pad; i++) {
        pad[i] = (uint8_t)(k0[i] ^ 0x5cu);
    }
    swarm_sha256_init(&ctx);
    swarm_sha256_update(&ctx, pad, sizeof pad);
    swarm_sha256_update(&ctx, inner, sizeof inner);
    swarm_sha256_final(&ctx, mac);
    memset(k0, 0, sizeof k0);
    memset(pad, 0, sizeof pad);
}

int swarm_equal_ct(const uint8_t *a, const uint8_t *b, size_t n)
{
    uint8_t diff = 0;
    size_t i;
    for (i = 0; i < n; i++) {
        diff |= (uint8_t)(a[i] ^ b[i]);
    }
    return diff == 0;
}
