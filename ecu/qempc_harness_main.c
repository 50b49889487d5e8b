/*
 * qempc_harness_main.c - run a file of harness records (see qempc_harness.h) through the
 * receiver, e.g. built with -fsanitize=address,undefined:
 *
 *   qempc_harness IN OUT [SYNC_FRAMES [MAX_NO_NEW_OR_REPEATED]]
 *
 * Test tool, not part of the core (it uses stdio and malloc).
 */
#include <stdio.h>
#include <stdlib.h>

#include "qempc_harness.h"

static qempc_harness_t harness;

int main(int argc, char **argv)
{
    FILE *f;
    long size;
    size_t n;
    uint8_t *in;
    uint8_t *out;
    unsigned long sync_frames = 2u;
    unsigned long max_no_new = QEMPC_E2E_MAX_NO_NEW_OFF;

    if (argc < 3) {
        (void)fprintf(stderr, "usage: %s IN OUT [SYNC_FRAMES [MAX_NO_NEW_OR_REPEATED]]\n", argv[0]);
        return 2;
    }
    if (argc > 3) {
        sync_frames = strtoul(argv[3], NULL, 10);
    }
    if (argc > 4) {
        max_no_new = strtoul(argv[4], NULL, 10);
    }
    f = fopen(argv[1], "rb");
    if (f == NULL || fseek(f, 0, SEEK_END) != 0 || (size = ftell(f)) < 0 || fseek(f, 0, SEEK_SET) != 0) {
        (void)fprintf(stderr, "cannot read %s\n", argv[1]);
        return 1;
    }
    n = (size_t)size / QEMPC_HARNESS_IN_SIZE;
    in = malloc(n * QEMPC_HARNESS_IN_SIZE + 1u);
    out = malloc(n * QEMPC_HARNESS_OUT_SIZE + 1u);
    if (in == NULL || out == NULL || fread(in, QEMPC_HARNESS_IN_SIZE, n, f) != n) {
        (void)fprintf(stderr, "cannot read %s\n", argv[1]);
        return 1;
    }
    (void)fclose(f);
    qempc_harness_init(&harness, (uint8_t)sync_frames, (uint8_t)max_no_new);
    (void)qempc_harness_run(&harness, in, n, out);
    f = fopen(argv[2], "wb");
    if (f == NULL || fwrite(out, QEMPC_HARNESS_OUT_SIZE, n, f) != n || fclose(f) != 0) {
        (void)fprintf(stderr, "cannot write %s\n", argv[2]);
        return 1;
    }
    free(in);
    free(out);
    (void)printf("%lu records\n", (unsigned long)n);
    return 0;
}
