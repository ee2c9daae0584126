/* qemu_insn_plugin.c - TCG plugin: exact count of the guest instructions executed, per translation block.
 *
 * Usage: qemu-system-arm ... -plugin build/tools/libqemu_insn.so,outfile=counts.txt
 * At exit (QEMU ends on the guest's semihosting exit or on SIGTERM/SIGINT) it writes one line per
 * translation block that ran:   <exec count> <insn vaddr> <insn vaddr> ...   (hex addresses)
 * and a first line "total <instructions>". bench/insn_per_tick.py maps the addresses to functions with the
 * image's symbol table. A TB is counted when it starts (inline add, no helper call); without -icount a TB
 * is left early only by an exception inside it, which the firmware's hot path does not raise, so the
 * counts are exact instruction counts.
 *
 * Debian's qemu-system-arm ships no qemu-plugin.h, so the few declarations used are written out below
 * from the documented, stable plugin API of QEMU 7.x (QEMU_PLUGIN_VERSION 1; docs/devel/tcg-plugins.rst).
 * They must match the ABI of that API version: opaque handles, uint64_t ids and addresses, size_t counts.
 * Build: gcc -shared -fPIC -O2 -o libqemu_insn.so tools/qemu_insn_plugin.c   (tools/build.sh does it)
 */
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

/* ---- plugin API v1 (declarations as documented for QEMU 7.x) ---- */
#define PLUGIN_EXPORT __attribute__((visibility("default")))
typedef uint64_t qemu_plugin_id_t;
typedef struct {
    const char *target_name;
    struct {
        int min;
        int cur;
    } version;
    bool system_emulation;
    union {
        struct {
            int smp_vcpus;
            int max_vcpus;
        } system;
    };
} qemu_info_t;
struct qemu_plugin_tb;
struct qemu_plugin_insn;
enum qemu_plugin_op { QEMU_PLUGIN_INLINE_ADD_U64 };
typedef void (*qemu_plugin_vcpu_tb_trans_cb_t)(qemu_plugin_id_t id, struct qemu_plugin_tb *tb);
typedef void (*qemu_plugin_udata_cb_t)(qemu_plugin_id_t id, void *userdata);
void qemu_plugin_register_vcpu_tb_trans_cb(qemu_plugin_id_t id, qemu_plugin_vcpu_tb_trans_cb_t cb);
void qemu_plugin_register_vcpu_tb_exec_inline(struct qemu_plugin_tb *tb, enum qemu_plugin_op op, void *ptr,
                                              uint64_t imm);
size_t qemu_plugin_tb_n_insns(const struct qemu_plugin_tb *tb);
struct qemu_plugin_insn *qemu_plugin_tb_get_insn(const struct qemu_plugin_tb *tb, size_t idx);
uint64_t qemu_plugin_insn_vaddr(const struct qemu_plugin_insn *insn);
void qemu_plugin_register_atexit_cb(qemu_plugin_id_t id, qemu_plugin_udata_cb_t cb, void *userdata);
void qemu_plugin_outs(const char *string);
/* ---- end of the API declarations ---- */

PLUGIN_EXPORT int qemu_plugin_version = 1;

/* One record per translation (a block retranslated gets a second record; both are summed by address). */
typedef struct tb_rec {
    uint64_t count;        /* executions, incremented inline by the translated code */
    struct tb_rec *next;
    size_t n;
    uint32_t vaddr[];      /* the block's instruction addresses (32-bit guest) */
} tb_rec_t;

static tb_rec_t *g_recs;
static char g_outfile[512] = "insn_counts.txt";

static void tb_trans(qemu_plugin_id_t id, struct qemu_plugin_tb *tb)
{
    (void)id;
    size_t n = qemu_plugin_tb_n_insns(tb);
    tb_rec_t *r = calloc(1, sizeof *r + n * sizeof r->vaddr[0]);
    if (r == NULL) {
        return;
    }
    r->n = n;
    for (size_t i = 0; i < n; i++) {
        r->vaddr[i] = (uint32_t)qemu_plugin_insn_vaddr(qemu_plugin_tb_get_insn(tb, i));
    }
    /* translation runs under QEMU's TB lock with one vCPU: a plain list insert is safe */
    r->next = g_recs;
    g_recs = r;
    qemu_plugin_register_vcpu_tb_exec_inline(tb, QEMU_PLUGIN_INLINE_ADD_U64, &r->count, 1);
}

static void at_exit(qemu_plugin_id_t id, void *p)
{
    (void)id;
    (void)p;
    FILE *f = fopen(g_outfile, "w");
    if (f == NULL) {
        qemu_plugin_outs("qemu_insn_plugin: cannot open the output file\n");
        return;
    }
    uint64_t total = 0;
    for (tb_rec_t *r = g_recs; r != NULL; r = r->next) {
        total += r->count * r->n;
    }
    fprintf(f, "total %llu\n", (unsigned long long)total);
    for (tb_rec_t *r = g_recs; r != NULL; r = r->next) {
        if (r->count == 0) {
            continue;
        }
        fprintf(f, "%llu", (unsigned long long)r->count);
        for (size_t i = 0; i < r->n; i++) {
            fprintf(f, " %x", r->vaddr[i]);
        }
        fputc('\n', f);
    }
    fclose(f);
}

PLUGIN_EXPORT int qemu_plugin_install(qemu_plugin_id_t id, const qemu_info_t *info, int argc, char **argv)
{
    (void)info;
    for (int i = 0; i < argc; i++) {
        if (strncmp(argv[i], "outfile=", 8) == 0) {
            snprintf(g_outfile, sizeof g_outfile, "%s", argv[i] + 8);
        }
    }
    qemu_plugin_register_vcpu_tb_trans_cb(id, tb_trans);
    qemu_plugin_register_atexit_cb(id, at_exit, NULL);
    return 0;
}
