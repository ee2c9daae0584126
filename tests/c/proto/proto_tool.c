/* proto_tool.c - line-oriented bridge to the C codec for the Python cross tests and the vector test.
 *
 *   enc <text form>   ->  <frame hex>        (mflc_msg_parse + mflc_frame_encode)
 *   dec <frame hex>   ->  <text form>        (mflc_deframer_push over the bytes + mflc_msg_print)
 *   any failure       ->  ERR <negative code>
 * With one argument (a vectors.txt path) it checks every golden vector both ways and prints
 * "N passed, N failed"; exit status 1 if any failed.
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "frame.h"
#include "mflc_msgs.h"

static char line[8192];
static char text[8192];
static uint8_t bytes[4096];
static char hex[8192];

static int unhex(const char *s, uint8_t *out, size_t cap)
{
    size_t n = 0;
    while (s[0] && s[1] && s[0] != '\n' && s[0] != '\t') {
        unsigned v;
        if (n >= cap || sscanf(s, "%2x", &v) != 1) return -1;
        out[n++] = (uint8_t)v;
        s += 2;
    }
    return (int)n;
}

static void tohex(const uint8_t *b, size_t n, char *out)
{
    for (size_t i = 0; i < n; i++) sprintf(out + 2 * i, "%02x", b[i]);
    out[2 * n] = 0;
}

/* Decodes a byte string holding one frame (delimiter included) through the deframer. */
static int decode_bytes(const uint8_t *b, size_t n, mflc_msg_t *msg)
{
    static mflc_deframer_t d;
    mflc_deframer_init(&d);
    int got = 0;
    for (size_t i = 0; i < n; i++) {
        int rc = mflc_deframer_push(&d, b[i], msg);
        if (rc < 0) return rc;
        if (rc == 1) got = 1;
    }
    return got ? 0 : -MFLC_ERROR_LENGTH;
}

static int check_vectors(const char *path)
{
    FILE *f = fopen(path, "r");
    if (!f) {
        fprintf(stderr, "cannot open %s\n", path);
        return 2;
    }
    int pass = 0, fail = 0;
    static mflc_msg_t msg;
    while (fgets(line, sizeof line, f)) {
        if (line[0] == '#' || line[0] == '\n') continue;
        char *name = strtok(line, "\t");
        char *fhex = strtok(NULL, "\t");
        char *want = strtok(NULL, "\n");
        if (!name || !fhex || !want) { fail++; continue; }
        int n = unhex(fhex, bytes, sizeof bytes);
        int ok = n > 0 && decode_bytes(bytes, (size_t)n, &msg) == 0 && mflc_msg_print(&msg, text, sizeof text) > 0 &&
                 strcmp(text, want) == 0;
        if (!ok) printf("FAIL decode %s: got '%s'\n", name, text);
        /* re-encode from the text form */
        int ok2 = mflc_msg_parse(want, &msg) == 0;
        uint8_t enc[MFLC_FRAME_MAX_ENCODED];
        int m = ok2 ? mflc_frame_encode(&msg, enc, sizeof enc) : -1;
        if (m > 0) tohex(enc, (size_t)m, hex);
        ok2 = ok2 && m == n && strcmp(hex, fhex) == 0;
        if (!ok2) printf("FAIL encode %s\n", name);
        if (ok && ok2) pass++; else fail++;
    }
    fclose(f);
    printf("%d passed, %d failed\n", pass, fail);
    return fail ? 1 : 0;
}

int main(int argc, char **argv)
{
    if (argc > 1) return check_vectors(argv[1]);
    static mflc_msg_t msg;
    setvbuf(stdout, NULL, _IOLBF, 0);
    while (fgets(line, sizeof line, stdin)) {
        line[strcspn(line, "\n")] = 0;
        if (strncmp(line, "enc ", 4) == 0) {
            uint8_t enc[MFLC_FRAME_MAX_ENCODED];
            int rc = mflc_msg_parse(line + 4, &msg);
            int m = rc == 0 ? mflc_frame_encode(&msg, enc, sizeof enc) : -MFLC_ERROR_ARG;
            if (m < 0) { printf("ERR %d\n", m); continue; }
            tohex(enc, (size_t)m, hex);
            printf("%s\n", hex);
        } else if (strncmp(line, "dec ", 4) == 0) {
            int n = unhex(line + 4, bytes, sizeof bytes);
            int rc = n < 0 ? -MFLC_ERROR_ARG : decode_bytes(bytes, (size_t)n, &msg);
            if (rc == 0 && mflc_msg_print(&msg, text, sizeof text) < 0) rc = -MFLC_ERROR_ARG;
            if (rc < 0) { printf("ERR %d\n", rc); continue; }
            printf("%s\n", text);
        } else {
            printf("ERR %d\n", -MFLC_ERROR_ARG);
        }
    }
    return 0;
}
