/* fuzz_proto.c - fuzz harness over the deframer and every message decoder (untrusted bytes).
 *
 * Built two ways from this one file:
 *   clang -fsanitize=fuzzer,address,undefined ...            -> libFuzzer target (corpus in tests/fuzz/corpus)
 *   cc -DMFLC_FUZZ_STANDALONE -fsanitize=address,undefined   -> stand-alone: replays files given as arguments,
 *                                                               or runs N seeded random inputs (-n N -s SEED)
 * Properties checked: no read past any buffer (sanitizers); every decoded message re-encodes and decodes to
 * the same struct (decode -> encode -> decode round trip); payload decoders accept exactly the lengths the
 * schema allows.
 */
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "frame.h"
#include "mflc_msgs.h"

static void fail(const char *what)
{
    fprintf(stderr, "fuzz property violated: %s\n", what);
    abort();
}

static void roundtrip(const mflc_msg_t *m)
{
    static uint8_t enc[MFLC_FRAME_MAX_ENCODED];
    static mflc_msg_t back, again;
    int n = mflc_frame_encode(m, enc, sizeof enc);
    if (n <= 0) fail("decoded message does not re-encode");
    if (mflc_frame_decode(enc, (size_t)n - 1u, &back) != 0) fail("re-encoded frame does not decode");
    /* compare by re-encoding the payloads (struct padding may differ) */
    static uint8_t p1[MFLC_MAX_PAYLOAD], p2[MFLC_MAX_PAYLOAD];
    int a = mflc_encode_payload(m, p1, sizeof p1);
    int b = mflc_encode_payload(&back, p2, sizeof p2);
    if (a != b || a < 0 || memcmp(p1, p2, (size_t)a) != 0) fail("round trip changed the message");
    (void)again;
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);
int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    static mflc_deframer_t d;
    static mflc_msg_t m;
    mflc_deframer_init(&d);
    for (size_t i = 0; i < size; i++) {
        int rc = mflc_deframer_push(&d, data[i], &m);
        if (rc == 1) roundtrip(&m);
    }
    /* every payload decoder directly: first byte picks the id, the rest is the payload */
    if (size >= 1) {
        const mflc_msg_info_t *info = mflc_msg_info(data[0]);
        int rc = mflc_decode_payload(data[0], data + 1, size - 1, &m);
        if (info == NULL && rc != -MFLC_ERROR_UNKNOWN_MSG) fail("unknown id accepted");
        if (rc == 0) {
            size_t len = size - 1;
            if (len < info->min_len || len > info->max_len) fail("decoder accepted a wrong length");
            roundtrip(&m);
        }
    }
    return 0;
}

#ifdef MFLC_FUZZ_STANDALONE
static uint32_t xs(uint32_t *s)
{
    *s ^= *s << 13;
    *s ^= *s >> 17;
    *s ^= *s << 5;
    return *s;
}

int main(int argc, char **argv)
{
    long iters = 0;
    uint32_t seed = 1;
    int files = 0;
    static uint8_t buf[1 << 16];
    for (int i = 1; i < argc; i++) {
        if (strcmp(argv[i], "-n") == 0 && i + 1 < argc) { iters = atol(argv[++i]); continue; }
        if (strcmp(argv[i], "-s") == 0 && i + 1 < argc) { seed = (uint32_t)strtoul(argv[++i], NULL, 0); continue; }
        FILE *f = fopen(argv[i], "rb");
        if (!f) { fprintf(stderr, "cannot open %s\n", argv[i]); return 2; }
        size_t n = fread(buf, 1, sizeof buf, f);
        fclose(f);
        LLVMFuzzerTestOneInput(buf, n);
        files++;
    }
    /* random inputs: mostly valid frames with mutations, so the decoders are reached */
    for (long it = 0; it < iters; it++) {
        size_t n = 0;
        uint32_t kind = xs(&seed) % 4u;
        if (kind == 0) {
            n = xs(&seed) % 700u;
            for (size_t i = 0; i < n; i++) buf[i] = (uint8_t)xs(&seed);
        } else {
            static mflc_msg_t m;
            memset(&m, 0, sizeof m);
            m.id = (uint8_t)(1u + xs(&seed) % MFLC_MSG_COUNT);
            uint8_t pl[MFLC_MAX_PAYLOAD];
            const mflc_msg_info_t *info = mflc_msg_info(m.id);
            size_t len = info->min_len + (info->var_elem ? (xs(&seed) % (1u + (info->max_len - info->min_len) / info->var_elem)) * info->var_elem : 0u);
            for (size_t i = 0; i < len; i++) pl[i] = (uint8_t)xs(&seed);
            if (mflc_decode_payload(m.id, pl, len, &m) != 0) fail("valid length refused");
            int k = mflc_frame_encode(&m, buf, sizeof buf);
            if (k <= 0) fail("encode");
            n = (size_t)k;
            if (kind == 2 && n > 1) buf[xs(&seed) % (n - 1)] ^= (uint8_t)(1u << (xs(&seed) % 8u));
            if (kind == 3) n = xs(&seed) % (n + 1);
        }
        LLVMFuzzerTestOneInput(buf, n);
    }
    printf("fuzz standalone: %d files, %ld random inputs, 0 crashes\n", files, iters);
    return 0;
}
#endif
