/* fuzz_proto.c - fuzz harness over the deframer and every message decoder (untrusted bytes).
 *
 * Built two ways from this one file:
 *   clang -fsanitize=fuzzer,address,undefined ...            -> libFuzzer target (corpus in tests/fuzz/corpus)
 *   cc -DMFLC_FUZZ_STANDALONE -fsanitize=address,undefined   -> stand-alone: replays files given as arguments,
 *                                                               or runs N seeded random inputs (-n N -s SEED)
 * Properties checked: no read past any buffer (sanitizers); every decoded message re-encodes and decodes to
 * the same struct (decode -> encode -> decode round trip); payload decoders accept exactly the lengths the
 * schema allows; the batch mflc_deframer_feed() in chunks of varying size gives the same results, frame for
 * frame, as mflc_deframer_push() byte by byte.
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

/* Results of one deframing run: the return code at each delimiter and the payload of each message. */
#define MAX_RESULTS 4096
typedef struct {
    size_t n;
    int rc[MAX_RESULTS];
    uint8_t id[MAX_RESULTS];
    uint32_t sum[MAX_RESULTS]; /* FNV-1a of the re-encoded payload */
} results_t;

static void note(results_t *r, int rc, const mflc_msg_t *m)
{
    if (r->n >= MAX_RESULTS) return;
    r->rc[r->n] = rc;
    r->id[r->n] = rc == 1 ? m->id : 0;
    uint32_t h = 2166136261u;
    if (rc == 1) {
        static uint8_t p[MFLC_MAX_PAYLOAD];
        int len = mflc_encode_payload(m, p, sizeof p);
        for (int i = 0; i < len; i++) h = (h ^ p[i]) * 16777619u;
    }
    r->sum[r->n] = h;
    r->n++;
}

/* feed() in chunks of 1..64 bytes, the sizes taken from the data itself, must match push() byte by byte */
static void check_feed(const uint8_t *data, size_t size, const results_t *by_push)
{
    static mflc_deframer_t d;
    static mflc_msg_t m;
    static results_t r;
    r.n = 0;
    mflc_deframer_init(&d);
    size_t i = 0, k = 0;
    while (i < size) {
        size_t chunk = 1u + (size_t)(data[k++ % size] % 64u);
        if (chunk > size - i) chunk = size - i;
        const uint8_t *p = data + i;
        size_t left = chunk;
        while (left > 0) {
            int rc;
            size_t used = mflc_deframer_feed(&d, p, left, &m, &rc);
            if (used == 0 || used > left) fail("feed consumed no bytes or too many");
            if (p[used - 1] == 0) {
                note(&r, rc, &m);
            } else if (rc != 0 || used != left) {
                fail("feed stopped before a delimiter or reported without one");
            }
            p += used;
            left -= used;
        }
        i += chunk;
    }
    if (r.n != by_push->n) fail("feed and push saw a different number of delimiters");
    for (size_t j = 0; j < r.n; j++) {
        if (r.rc[j] != by_push->rc[j] || r.id[j] != by_push->id[j] || r.sum[j] != by_push->sum[j])
            fail("feed and push decoded differently");
    }
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);
int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    static mflc_deframer_t d;
    static mflc_msg_t m;
    static results_t by_push;
    by_push.n = 0;
    mflc_deframer_init(&d);
    for (size_t i = 0; i < size; i++) {
        int rc = mflc_deframer_push(&d, data[i], &m);
        if (data[i] == 0) note(&by_push, rc, &m);
        if (rc == 1) roundtrip(&m);
    }
    check_feed(data, size, &by_push);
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
