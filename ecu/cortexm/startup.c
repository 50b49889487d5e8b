/*
 * startup.c - minimal Cortex-M4F / M7 startup for the qempc bare-metal images (issue 23):
 * the vector table, the reset handler (FPU on, .data copied, .bss zeroed, main called) and a
 * default handler. Linked with qempc.ld. A user's firmware has its own; this one makes
 * ecu/main_baremetal.c a complete image for the size figures and for QEMU's mps2 boards.
 */
#include <stdint.h>

extern uint32_t __data_load;
extern uint32_t __data_start;
extern uint32_t __data_end;
extern uint32_t __bss_start;
extern uint32_t __bss_end;
extern uint32_t __stack_top;

int main(void);
void qempc_reset_handler(void);
void qempc_default_handler(void);
void qempc_exit(int status);

void qempc_default_handler(void)
{
    for (;;) {
    }
}

typedef void (*qempc_vector_t)(void);

__attribute__((section(".vectors"), used)) static const qempc_vector_t qempc_vectors[16] = {
    (qempc_vector_t)(uintptr_t)&__stack_top, /* initial SP */
    qempc_reset_handler,
    qempc_default_handler, /* NMI */
    qempc_default_handler, /* HardFault */
    qempc_default_handler, /* MemManage */
    qempc_default_handler, /* BusFault */
    qempc_default_handler, /* UsageFault */
    0, 0, 0, 0,
    qempc_default_handler, /* SVC */
    qempc_default_handler, /* DebugMon */
    0,
    qempc_default_handler, /* PendSV */
    qempc_default_handler  /* SysTick */
};

#define QEMPC_CPACR (*(volatile uint32_t *)0xE000ED88u)

/* Weak: the QEMU firmware ends through semihosting; a real image never returns from main. */
__attribute__((weak)) void qempc_exit(int status)
{
    (void)status;
    for (;;) {
    }
}

void qempc_reset_handler(void)
{
    uint32_t *src = &__data_load;
    uint32_t *dst;
    QEMPC_CPACR |= (0xFu << 20); /* CP10, CP11: full access (the FPU) */
    __asm__ volatile("dsb\n isb" ::: "memory");
    dst = &__data_start;
    while (dst < &__data_end) {
        *dst = *src;
        dst++;
        src++;
    }
    dst = &__bss_start;
    while (dst < &__bss_end) {
        *dst = 0u;
        dst++;
    }
    qempc_exit(main());
}
