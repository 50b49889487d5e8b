/*
 * qemu_replay.c - replay recorded lockstep cycles through qempc_step (ecu/main_baremetal.c) and
 * print per service call the instructions it took (issue 23).
 *
 * The events (replay_data.c, written by ecu/qempc_mains.py from a HIL run's bus.blf and
 * cycles.csv): the frames received at time now, then qempc_step. On Cortex-M (QEMU mps2-an386 /
 * -an500 with -icount shift=7) the SysTick counter runs at the 25 MHz CPU clock while each
 * instruction takes 128 ns of virtual time: instructions = (ticks - base) / 3.2 ("cal500" is a
 * loop of 500 instructions, the check). Output through semihosting. Built for the host (no
 * __arm__), the same replay prints through stdio and ticks 0: the decisions to compare.
 *
 * Per event with a cycle: "c <event> <ticks> <u> <mode> <faults> <leaf> <n_tx> <tx crc>".
 */
#include <stdint.h>
#include <string.h>

#include "main_baremetal.h"
#include "replay_data.h"

#if defined(__arm__)
static int semi(int op, const void *arg)
{
    register int r0 __asm__("r0") = op;
    register const void *r1 __asm__("r1") = arg;
    __asm__ volatile("bkpt 0xAB" : "+r"(r0) : "r"(r1) : "memory");
    return r0;
}
static char buf[256];
static unsigned pos;
static void flush(void)
{
    buf[pos] = 0;
    (void)semi(0x04, buf);
    pos = 0u;
}
void qempc_exit(int status);
void qempc_exit(int status)
{
    flush();
    /* AArch32 SYS_EXIT: r1 is the reason itself; ADP_Stopped_ApplicationExit, else RunTimeErrorUnknown */
    (void)semi(0x18, (const void *)(uintptr_t)((status == 0) ? 0x20026u : 0x20023u));
    for (;;) {
    }
}
#define SYST_CSR (*(volatile uint32_t *)0xE000E010u)
#define SYST_RVR (*(volatile uint32_t *)0xE000E014u)
#define SYST_CVR (*(volatile uint32_t *)0xE000E018u)
static uint32_t now_ticks(void) { return SYST_CVR; }
static uint32_t elapsed(uint32_t t0, uint32_t t1) { return (t0 - t1) & 0xFFFFFFu; } /* counts down */
#else
#include <stdio.h>
static char buf[256];
static unsigned pos;
static void flush(void)
{
    buf[pos] = 0;
    (void)fputs(buf, stdout);
    pos = 0u;
}
static uint32_t now_ticks(void) { return 0u; }
static uint32_t elapsed(uint32_t t0, uint32_t t1) { return t0 - t1; }
#endif

static void putc_(char c)
{
    buf[pos] = c;
    pos++;
    if (pos >= (sizeof(buf) - 1u)) {
        flush();
    }
}
static void puts_(const char *s)
{
    const char *p = s;
    while (*p != '\0') {
        putc_(*p);
        p++;
    }
}
static void putu(uint32_t u)
{
    static const char digits[] = "0123456789";
    char t[12];
    int n = 0;
    uint32_t r = u;
    do {
        t[n] = digits[r % 10u];
        n++;
        r /= 10u;
    } while (r != 0u);
    while (n > 0) {
        n--;
        putc_(t[n]);
    }
}
static void puti(int32_t i)
{
    if (i < 0) {
        putc_('-');
        putu((uint32_t)(-i));
    } else {
        putu((uint32_t)i);
    }
}

int main(void);
int main(void)
{
    static qempc_frame_t rx[QEMPC_REPLAY_MAX_RX];
    static qempc_frame_t tx[QEMPC_CORE_MAX_TX];
    uint32_t e;
    uint32_t t0;
    uint32_t t1;
#if defined(__arm__)
    SYST_RVR = 0xFFFFFFu;
    SYST_CVR = 0u;
    SYST_CSR = 5u;
    t0 = now_ticks();
    t1 = now_ticks();
    puts_("base ");
    putu(elapsed(t0, t1));
    putc_('\n');
    t0 = now_ticks();
    __asm__ volatile("movs r2, #250\n 1: subs r2, r2, #1\n bne 1b" ::: "r2", "cc");
    t1 = now_ticks();
    puts_("cal500 ");
    putu(elapsed(t0, t1));
    putc_('\n');
#endif
    puts_("size ");
    putu((uint32_t)qempc_core_size());
    putc_('\n');
    for (e = 0u; e < QEMPC_REPLAY_N_EVENTS; e++) {
        const qempc_replay_event_t *ev = &qempc_replay_events[e];
        uint32_t i;
        size_t n;
        if (ev->reset != 0u) {
            (void)qempc_step_init();
            puts_("run ");
            putu(e);
            putc_('\n');
        }
        for (i = 0u; i < ev->n_frames; i++) {
            const qempc_replay_frame_t *f = &qempc_replay_frames[ev->first_frame + i];
            (void)memset(&rx[i], 0, sizeof rx[i]);
            rx[i].id = f->id;
            rx[i].dlc = f->len;
            rx[i].len = f->len;
            (void)memcpy(rx[i].data, f->data, 8u);
        }
        t0 = now_ticks();
        n = qempc_step(ev->now, rx, ev->n_frames, ev->compute, tx, QEMPC_CORE_MAX_TX);
        t1 = now_ticks();
        if (n > 0u) {
            const qempc_core_record_t *rec = qempc_core_record(qempc_step_core());
            uint32_t crc = 0u;
            size_t k;
            size_t b;
            for (k = 0u; k < n; k++) {
                for (b = 0u; b < tx[k].len; b++) {
                    crc = (crc * 31u) ^ tx[k].data[b];
                }
                crc = (crc * 31u) ^ tx[k].id;
            }
            puts_("c ");
            putu(e);
            putc_(' ');
            putu(elapsed(t0, t1));
            putc_(' ');
            puti(rec->u);
            putc_(' ');
            putu(rec->mode);
            putc_(' ');
            putu(rec->faults);
            putc_(' ');
            puti(rec->leaf);
            putc_(' ');
            putu((uint32_t)n);
            putc_(' ');
            putu(crc);
            putc_('\n');
        }
    }
    puts_("end\n");
    flush();
    return 0;
}
