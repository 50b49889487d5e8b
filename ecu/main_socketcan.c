/*
 * main_socketcan.c - the C controller core (qempc_core.h) in real time on a Linux SocketCAN
 * interface (issue 23): a Linux ECU or a rapid-prototyping box.
 *
 *   qempc_socketcan IFACE [--duration S] [--cycle-log FILE] [--no-deadline-check] [--quiet]
 *
 * The schedule is runtime/schedule.py TriggeredLoop._run_until: block in the receive up to the
 * core's watchdog deadline (poll on the raw socket, CLOCK_MONOTONIC); a new trigger frame
 * (ClutchPosition) -> drain the socket, wait at most [loop] sync_wait for the same sample's
 * ClutchPressure, then a triggered cycle; the deadline passed -> drain, then a triggered cycle if a
 * trigger came right at the deadline, else a watchdog cycle. The ValveCommand is sent with the
 * [send] retries and back-off (runtime/sender.py), the status pages once each. SIGINT / SIGTERM
 * (or the end of --duration): qempc_core_close's failsafe ValveCommand and final STOPPED status
 * (with retries), a JSON summary on stdout, exit status 0. --cycle-log writes the core's per-cycle
 * record as CSV with the columns of runtime.cyclelog (load_cycle_record reads it).
 *
 * Reaction latency as the Python runtime measures it: the ValveCommand's send time (CLOCK_REALTIME)
 * minus the kernel's receive timestamp of the trigger frame (SO_TIMESTAMPNS).
 * This file uses stdio and the socket API; the core (qempc_core.c) uses neither.
 */
#define _GNU_SOURCE 1

#include <errno.h>
#include <math.h>
#include <net/if.h>
#include <poll.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/ioctl.h>
#include <sys/socket.h>
#include <sys/uio.h>
#include <time.h>
#include <unistd.h>

#include <linux/can.h>
#include <linux/can/raw.h>

#include "qempc_core.h"

static volatile sig_atomic_t stop_requested = 0;

static void on_signal(int sig)
{
    (void)sig;
    stop_requested = 1;
}

static double clock_s(clockid_t id)
{
    struct timespec ts;
    (void)clock_gettime(id, &ts);
    return (double)ts.tv_sec + (1e-9 * (double)ts.tv_nsec);
}

static double mono(void) { return clock_s(CLOCK_MONOTONIC); }
static double wall(void) { return clock_s(CLOCK_REALTIME); }

typedef struct {
    int fd;
    uint32_t recv_errors;
    uint32_t sync_timeouts;
    uint32_t send_retries;
    double trigger_stamp; /* kernel receive time (CLOCK_REALTIME) of the latest trigger frame */
} bus_t;

static int open_bus(bus_t *bus, const char *ifname)
{
    struct sockaddr_can addr;
    struct ifreq ifr;
    int on = 1;
    can_err_mask_t err_mask = CAN_ERR_MASK;
    (void)memset(bus, 0, sizeof *bus);
    bus->trigger_stamp = (double)NAN;
    bus->fd = socket(PF_CAN, SOCK_RAW, CAN_RAW);
    if (bus->fd < 0) {
        perror("socket(PF_CAN, SOCK_RAW, CAN_RAW)");
        return -1;
    }
    (void)memset(&ifr, 0, sizeof ifr);
    if (strlen(ifname) >= sizeof ifr.ifr_name) {
        (void)fprintf(stderr, "interface name too long: %s\n", ifname);
        return -1;
    }
    (void)strncpy(ifr.ifr_name, ifname, sizeof ifr.ifr_name - 1u);
    if (ioctl(bus->fd, SIOCGIFINDEX, &ifr) < 0) {
        (void)fprintf(stderr, "no CAN interface %s: %s\n", ifname, strerror(errno));
        return -1;
    }
    /* error frames as python-can's socketcan bus receives them (counted and rejected by the core) */
    (void)setsockopt(bus->fd, SOL_CAN_RAW, CAN_RAW_ERR_FILTER, &err_mask, sizeof err_mask);
    (void)setsockopt(bus->fd, SOL_SOCKET, SO_TIMESTAMPNS, &on, sizeof on);
    (void)memset(&addr, 0, sizeof addr);
    addr.can_family = AF_CAN;
    addr.can_ifindex = ifr.ifr_ifindex;
    if (bind(bus->fd, (struct sockaddr *)&addr, sizeof addr) < 0) {
        (void)fprintf(stderr, "bind %s: %s\n", ifname, strerror(errno));
        return -1;
    }
    return 0;
}

/* One frame within timeout [s] (0: do not block): 1 frame, 0 none, -1 an error (counted). */
static int recv_frame(bus_t *bus, double timeout, qempc_frame_t *out, double *stamp)
{
    struct can_frame cf;
    struct iovec iov;
    struct msghdr mh;
    char ctrl[CMSG_SPACE(sizeof(struct timespec))];
    struct cmsghdr *cm;
    ssize_t n;
    int flags = MSG_DONTWAIT;
    if (timeout > 0.0) {
        struct pollfd pfd;
        double ms_d = ceil(timeout * 1e3);
        int ms = (ms_d > 1e6) ? 1000000 : (int)ms_d;
        int r;
        pfd.fd = bus->fd;
        pfd.events = POLLIN;
        pfd.revents = 0;
        r = poll(&pfd, 1, (ms < 1) ? 1 : ms);
        if (r == 0) {
            return 0;
        }
        if (r < 0) {
            if (errno != EINTR) {
                bus->recv_errors++;
            }
            return 0;
        }
    }
    iov.iov_base = &cf;
    iov.iov_len = sizeof cf;
    (void)memset(&mh, 0, sizeof mh);
    mh.msg_iov = &iov;
    mh.msg_iovlen = 1;
    mh.msg_control = ctrl;
    mh.msg_controllen = sizeof ctrl;
    n = recvmsg(bus->fd, &mh, flags);
    if (n < 0) {
        if ((errno != EAGAIN) && (errno != EWOULDBLOCK) && (errno != EINTR)) {
            bus->recv_errors++;
            return -1;
        }
        return 0;
    }
    if ((size_t)n < sizeof cf) {
        bus->recv_errors++;
        return -1;
    }
    *stamp = wall();
    for (cm = CMSG_FIRSTHDR(&mh); cm != NULL; cm = CMSG_NXTHDR(&mh, cm)) {
        if ((cm->cmsg_level == SOL_SOCKET) && (cm->cmsg_type == SO_TIMESTAMPNS)) {
            struct timespec ts;
            (void)memcpy(&ts, CMSG_DATA(cm), sizeof ts);
            *stamp = (double)ts.tv_sec + (1e-9 * (double)ts.tv_nsec);
        }
    }
    (void)memset(out, 0, sizeof *out);
    out->flags = 0u;
    if ((cf.can_id & CAN_EFF_FLAG) != 0u) {
        out->flags |= QEMPC_FRAME_EXTENDED;
        out->id = cf.can_id & CAN_EFF_MASK;
    } else {
        out->id = cf.can_id & CAN_SFF_MASK;
    }
    if ((cf.can_id & CAN_RTR_FLAG) != 0u) {
        out->flags |= QEMPC_FRAME_REMOTE;
    }
    if ((cf.can_id & CAN_ERR_FLAG) != 0u) {
        out->flags |= QEMPC_FRAME_ERROR;
    }
    out->dlc = cf.can_dlc;
    out->len = (uint8_t)((cf.can_dlc > 8u) ? 8u : cf.can_dlc);
    (void)memcpy(out->data, cf.data, out->len);
    return 1;
}

/* One send attempt without blocking ([send] timeout = 0, as the Python sender). */
static int send_once(bus_t *bus, const qempc_frame_t *f)
{
    struct can_frame cf;
    ssize_t n;
    (void)memset(&cf, 0, sizeof cf);
    cf.can_id = ((f->flags & QEMPC_FRAME_EXTENDED) != 0u) ? ((f->id & CAN_EFF_MASK) | CAN_EFF_FLAG)
                                                           : (f->id & CAN_SFF_MASK);
    cf.can_dlc = (uint8_t)((f->len > 8u) ? 8u : f->len);
    (void)memcpy(cf.data, f->data, cf.can_dlc);
    n = send(bus->fd, &cf, sizeof cf, MSG_DONTWAIT);
    return (n == (ssize_t)sizeof cf) ? 0 : -1;
}

static void sleep_s(double s)
{
    if (s > 0.0) {
        struct timespec ts;
        double ns;
        ts.tv_sec = (time_t)s;
        ns = (s - (double)ts.tv_sec) * 1e9;
        ts.tv_nsec = (long)ns;
        (void)nanosleep(&ts, NULL);
    }
}

/* With the [send] retries and back-off (critical frames); the failed attempts into *errors. */
static int send_retrying(bus_t *bus, const qempc_frame_t *f, uint32_t *errors)
{
    uint32_t attempts = 1u + QEMPC_CORE_SEND_RETRIES;
    double delay = QEMPC_CORE_SEND_BACKOFF;
    uint32_t i;
    for (i = 0u; i < attempts; i++) {
        if (send_once(bus, f) == 0) {
            return 0;
        }
        (*errors)++;
        if ((i + 1u) < attempts) {
            bus->send_retries++;
            sleep_s(delay);
            delay *= 2.0;
        }
    }
    return -1;
}

/* ------------------------------------------------------------------ the cycle record (CSV) */
typedef struct {
    double prev_now;
    FILE *fp;
    uint32_t rows;
    uint32_t reserved;
} cycle_log_t;

static void put_d(FILE *fp, double x)
{
    if (isnan(x) != 0) {
        (void)fputs("nan,", fp);
    } else {
        (void)fprintf(fp, "%.17g,", x);
    }
}

static void log_header(cycle_log_t *lg)
{
    (void)fputs("cycle,t,wall,trigger,y,e,v,p_A,p_B,r,", lg->fp);
#if QEMPC_CORE_HAS_PREVIEW
    (void)fputs("r_N,", lg->fp);
#endif
    (void)fputs("leaf,depth,u,clamped,feasible,mode,faults,compute_us,latency_ms,period_ms,deadline_miss,lost,"
                "y_pred,e_pred,v_pred,p_A_pred\n", lg->fp);
}

static void log_row(cycle_log_t *lg, const qempc_core_record_t *rec, double wall_start)
{
    FILE *fp = lg->fp;
    double period = (lg->rows == 0u) ? (double)NAN : (1e3 * (rec->now - lg->prev_now));
    (void)fprintf(fp, "%lu,", (unsigned long)lg->rows);
    put_d(fp, rec->t);
    (void)fprintf(fp, "%.6f,%u,", wall_start, (unsigned)rec->triggered);
    put_d(fp, rec->y);
    put_d(fp, rec->e);
    put_d(fp, rec->v);
    put_d(fp, rec->p_a);
    put_d(fp, rec->p_b);
    put_d(fp, rec->r);
#if QEMPC_CORE_HAS_PREVIEW
    put_d(fp, rec->r_n);
#endif
    (void)fprintf(fp, "%ld,%ld,%ld,%u,%u,%u,%u,", (long)rec->leaf, (long)rec->depth, (long)rec->u,
                  (unsigned)rec->clamped, (unsigned)rec->feasible, (unsigned)rec->mode, (unsigned)rec->faults);
    put_d(fp, 1e6 * rec->compute);
    put_d(fp, 1e3 * rec->latency);
    put_d(fp, period);
    (void)fprintf(fp, "%u,%ld,", (unsigned)rec->miss, (long)rec->lost);
    put_d(fp, rec->y_pred);
    put_d(fp, rec->e_pred);
    put_d(fp, rec->v_pred);
    if (isnan(rec->p_a_pred) != 0) {
        (void)fputs("nan\n", fp);
    } else {
        (void)fprintf(fp, "%.17g\n", rec->p_a_pred);
    }
    if ((lg->rows % 100u) == 99u) {
        (void)fflush(fp);
    }
    lg->rows++;
    lg->prev_now = rec->now;
}

/* ------------------------------------------------------------------ the loop */
static qempc_core_t core;

static void handle(bus_t *bus, const qempc_frame_t *f, double stamp, double now, int *trig)
{
    if (qempc_core_receive(&core, f, now)) {
        bus->trigger_stamp = stamp;
        *trig = 1;
    }
}

static void drain(bus_t *bus, double now)
{
    qempc_frame_t f;
    double stamp = 0.0;
    int trig = 0;
    while (recv_frame(bus, 0.0, &f, &stamp) == 1) {
        handle(bus, &f, stamp, now, &trig);
    }
}

/* TriggeredLoop._sync_sample: wait at most sync_wait for the trigger sample's ClutchPressure. */
static double sync_sample(bus_t *bus, double now)
{
    double end;
    if (qempc_core_synced(&core) || !(QEMPC_CORE_SYNC_WAIT > 0.0)) {
        return now;
    }
    end = now + QEMPC_CORE_SYNC_WAIT;
    while (!qempc_core_synced(&core)) {
        qempc_frame_t f;
        double stamp = 0.0;
        int trig = 0;
        double remaining = end - mono();
        if (remaining <= 0.0) {
            bus->sync_timeouts++;
            break;
        }
        if (recv_frame(bus, remaining, &f, &stamp) == 1) {
            handle(bus, &f, stamp, mono(), &trig);
        }
    }
    return mono();
}

static void run_cycle(bus_t *bus, double now, bool triggered, cycle_log_t *lg)
{
    qempc_frame_t tx[QEMPC_CORE_MAX_TX];
    double wall_start = wall();
    double t_start = mono();
    double compute;
    double latency = (double)NAN;
    uint32_t errors = 0u;
    bool sent;
    size_t n;
    size_t k;
    qempc_core_decide(&core, now, triggered, &tx[0]);
    compute = mono() - t_start;
    sent = send_retrying(bus, &tx[0], &errors) == 0;
    if (sent && triggered) {
        latency = wall() - bus->trigger_stamp;
    }
    n = qempc_core_actuate(&core, sent, errors, latency, compute, &tx[1], QEMPC_CORE_MAX_TX - 1u);
    for (k = 0u; k < n; k++) {
        if (send_once(bus, &tx[1u + k]) != 0) {
            qempc_core_status_result(&core, k);
            break;
        }
    }
    if (lg->fp != NULL) {
        log_row(lg, qempc_core_record(&core), wall_start);
    }
}

static void usage(const char *prog)
{
    (void)fprintf(stderr,
            "usage: %s IFACE [--duration S] [--cycle-log FILE] [--no-deadline-check] [--quiet]\n"
            "The qempc C controller core in real time on a SocketCAN interface (e.g. vcan0, can0);\n"
            "stops on SIGINT/SIGTERM or after --duration seconds (failsafe valve, STOPPED status).\n",
            prog);
}

static void summary(const bus_t *bus, const cycle_log_t *lg, bool init_ok)
{
    static const char *const reasons[QEMPC_RX_N_RESULTS] = {
        "accepted", "unknown_id", "error_frame", "remote_frame", "can_fd_frame", "bad_length",
        "bad_crc", "counter", "wrong_sequence", "sync", "out_of_range"};
    const qempc_core_counters_t *c = &core.counters;
    size_t i;
    int first = 1;
    (void)printf("{\"controller\": \"qempc_core (C)\", \"init_ok\": %s, \"counters\": {\"cycles\": %lu, "
                 "\"triggered_cycles\": %lu, \"watchdog_cycles\": %lu, \"frames_received\": %lu, "
                 "\"error_frames\": %lu, \"send_errors\": %lu, \"send_failures\": %lu, \"send_retries\": %lu, "
                 "\"status_skipped\": %lu, \"controller_errors\": %lu, \"frames_sent\": %lu, \"recv_errors\": %lu, "
                 "\"sync_timeouts\": %lu}, \"rejections\": {",
                 init_ok ? "true" : "false", (unsigned long)c->cycles, (unsigned long)c->triggered_cycles,
                 (unsigned long)c->watchdog_cycles, (unsigned long)c->frames_received, (unsigned long)c->error_frames,
                 (unsigned long)c->send_errors, (unsigned long)c->send_failures, (unsigned long)bus->send_retries,
                 (unsigned long)c->status_skipped, (unsigned long)c->controller_errors, (unsigned long)c->frames_sent,
                 (unsigned long)bus->recv_errors, (unsigned long)bus->sync_timeouts);
    for (i = 1u; i < QEMPC_RX_N_RESULTS; i++) {
        if (core.dec.rejections[i] != 0u) {
            (void)printf("%s\"%s\": %lu", first ? "" : ", ", reasons[i], (unsigned long)core.dec.rejections[i]);
            first = 0;
        }
    }
    (void)printf("}, \"cycle_log_rows\": %lu, \"last_mode\": %u, \"last_faults\": %u}\n", (unsigned long)lg->rows,
                 (unsigned)core.rec.mode, (unsigned)core.last_faults);
}

int main(int argc, char **argv)
{
    const char *ifname = NULL;
    const char *log_path = NULL;
    double duration = -1.0;
    bool deadline_check = true;
    bool quiet = false;
    bus_t bus;
    cycle_log_t lg;
    struct sigaction sa;
    qempc_frame_t tx[QEMPC_CORE_MAX_TX];
    double t_start;
    double end;
    bool init_ok;
    bool running;
    size_t n;
    size_t k;
    int i;

    i = 1;
    while (i < argc) {
        if ((strcmp(argv[i], "--duration") == 0) && ((i + 1) < argc)) {
            char *rest = NULL;
            i++;
            duration = strtod(argv[i], &rest);
            if ((rest == NULL) || (*rest != '\0') || !(duration > 0.0)) {
                (void)fprintf(stderr, "--duration: a number of seconds > 0, got %s\n", argv[i]);
                return 2;
            }
        } else if ((strcmp(argv[i], "--cycle-log") == 0) && ((i + 1) < argc)) {
            i++;
            log_path = argv[i];
        } else if (strcmp(argv[i], "--no-deadline-check") == 0) {
            deadline_check = false;
        } else if ((strcmp(argv[i], "--quiet") == 0) || (strcmp(argv[i], "-q") == 0)) {
            quiet = true;
        } else if ((strcmp(argv[i], "-h") == 0) || (strcmp(argv[i], "--help") == 0)) {
            usage(argv[0]);
            return 0;
        } else if ((argv[i][0] != '-') && (ifname == NULL)) {
            ifname = argv[i];
        } else {
            usage(argv[0]);
            return 2;
        }
        i++;
    }
    if (ifname == NULL) {
        usage(argv[0]);
        return 2;
    }
    (void)memset(&lg, 0, sizeof lg);
    if (log_path != NULL) {
        lg.fp = fopen(log_path, "w");
        if (lg.fp == NULL) {
            (void)fprintf(stderr, "--cycle-log %s: %s\n", log_path, strerror(errno));
            return 2;
        }
        log_header(&lg);
        (void)fflush(lg.fp);
    }
    if (open_bus(&bus, ifname) != 0) {
        return 1;
    }
    (void)memset(&sa, 0, sizeof sa);
#if defined(__clang__)
#pragma clang diagnostic push
#pragma clang diagnostic ignored "-Wdisabled-macro-expansion" /* glibc's sa_handler macro */
#endif
    sa.sa_handler = on_signal;
#if defined(__clang__)
#pragma clang diagnostic pop
#endif
    (void)sigemptyset(&sa.sa_mask);
    sa.sa_flags = 0; /* no SA_RESTART: poll returns EINTR at once */
    (void)sigaction(SIGINT, &sa, NULL);
    (void)sigaction(SIGTERM, &sa, NULL);

    init_ok = qempc_core_init(&core);
    if (!init_ok) {
        (void)fprintf(stderr, "qempc_core_init: the configuration is unusable; only the failsafe valve is sent\n");
    }
    qempc_core_set_deadline_check(&core, deadline_check);
    if (!quiet) {
        (void)fprintf(stderr, "qempc_socketcan: %s, Ts %g s, tree %s\n", ifname, QEMPC_CORE_TS, QEMPC_CORE_TREE_HASH);
    }
    t_start = mono();
    qempc_core_start(&core, t_start);
    end = (double)INFINITY;
    if (duration > 0.0) {
        end = t_start + duration;
    }

    running = true;
    while (running && (stop_requested == 0)) {
        qempc_frame_t f;
        double stamp = 0.0;
        double now = mono();
        double deadline = qempc_core_deadline(&core);
        double timeout;
        int got = 0;
        int trig = 0;
        if (now >= end) {
            running = false;
        } else {
            timeout = ((deadline < end) ? deadline : end) - now;
            if (timeout > 0.0) {
                got = recv_frame(&bus, timeout, &f, &stamp);
            }
            if (stop_requested != 0) {
                running = false;
            } else {
                now = mono();
                if (got == 1) {
                    handle(&bus, &f, stamp, now, &trig);
                    if (trig != 0) {
                        drain(&bus, now);
                        run_cycle(&bus, sync_sample(&bus, now), true, &lg);
                    }
                } else if (now >= qempc_core_deadline(&core)) {
                    drain(&bus, now);
                    if (qempc_core_due(&core, now) == QEMPC_CORE_TRIGGERED) { /* arrived right at the deadline */
                        run_cycle(&bus, sync_sample(&bus, now), true, &lg);
                    } else {
                        run_cycle(&bus, now, false, &lg);
                    }
                } else {
                    /* neither a frame nor the deadline yet */
                }
            }
        }
    }

    n = qempc_core_close(&core, tx, QEMPC_CORE_MAX_TX);
    for (k = 0u; k < n; k++) {
        uint32_t errors = 0u;
        if (send_retrying(&bus, &tx[k], &errors) != 0) {
            (void)fprintf(stderr, "final frame %lu (id 0x%03lX) not sent\n", (unsigned long)k, (unsigned long)tx[k].id);
        }
    }
    if (lg.fp != NULL) {
        if (fclose(lg.fp) != 0) {
            (void)fprintf(stderr, "--cycle-log %s: %s\n", log_path, strerror(errno));
        }
    }
    (void)close(bus.fd);
    summary(&bus, &lg, init_ok);
    return 0;
}
