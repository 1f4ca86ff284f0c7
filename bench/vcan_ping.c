/* vcan_ping.c - the reference for bench/bench_can.py: SYNC -> two TPDOs round trips over a
 * CAN frame fd (a bilateral virtual bus data socket the caller opened and passes on, or any
 * socket that carries struct can_frame), timed in C on both ends.
 * Both take the SCHED_FIFO priority to run at from $VCAN_PING_PRIORITY (as the loop and the
 * emulator do; normal scheduling where not permitted).
 *   vcan_ping echo FD M S          answer each SYNC (0x080) with a TPDO-sized frame from 0x180+M
 *                               and 0x180+S, at once; nothing else (the raw echo)
 *   vcan_ping ping FD M S N HZ    NMT start to all, then N SYNCs, HZ per second (0: back to back),
 *                               each waiting (up to 10 ms) for a frame from 0x180+M and 0x180+S;
 *                               prints one round trip in ns per line (-1: a reply missing)
 */
#define _GNU_SOURCE
#include <poll.h>
#include <sched.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <time.h>

static int FD;

static int64_t now_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * 1000000000 + ts.tv_nsec;
}

static void frame(uint8_t *f, uint32_t id, int len, uint8_t b0)
{
    memset(f, 0, 16);
    memcpy(f, &id, 4);
    f[4] = (uint8_t)len;
    f[8] = b0;
}

int main(int argc, char **argv)
{
    uint8_t f[72], out[16];
    uint32_t m, s;
    const char *mode;
    if (argc < 5)
        return 2;
    mode = argv[1];
    if (getenv("VCAN_PING_PRIORITY")) {
        struct sched_param sp = {.sched_priority = atoi(getenv("VCAN_PING_PRIORITY"))};
        if (sp.sched_priority > 0)
            sched_setscheduler(0, SCHED_FIFO, &sp); /* best effort, as the loop's */
    }
    argv++;
    argc--;
    FD = atoi(argv[1]);
    m = 0x180u + (uint32_t)atoi(argv[2]);
    s = 0x180u + (uint32_t)atoi(argv[3]);
    if (!strcmp(mode, "echo")) {
        for (;;) {
            ssize_t n = recv(FD, f, sizeof f, 0);
            uint32_t id;
            if (n <= 0)
                return 0;
            memcpy(&id, f, 4);
            if (n != 16 || id != 0x080u)
                continue;
            frame(out, m, 8, f[8]);
            send(FD, out, 16, MSG_NOSIGNAL);
            frame(out, s, 8, f[8]);
            send(FD, out, 16, MSG_NOSIGNAL);
        }
    }
    if (!strcmp(mode, "ping") && argc == 6) {
        long n = atol(argv[4]), i;
        double hz = atof(argv[5]);
        int64_t period = hz > 0 ? (int64_t)(1e9 / hz) : 0, next = now_ns();
        int64_t *rtt = calloc((size_t)n, sizeof *rtt);
        if (!rtt)
            return 1;
        frame(out, 0x000, 2, 0x01); /* NMT start, all nodes */
        send(FD, out, 16, MSG_NOSIGNAL);
        for (i = 0; i < n; i++) {
            int got_m = 0, got_s = 0;
            int64_t t0, deadline;
            if (period) {
                struct timespec ts;
                next += period;
                ts.tv_sec = next / 1000000000;
                ts.tv_nsec = next % 1000000000;
                clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL);
            }
            while (recv(FD, f, sizeof f, MSG_DONTWAIT) > 0) /* late replies of the last one */
                ;
            frame(out, 0x080, 1, (uint8_t)(i % 240 + 1));
            t0 = now_ns();
            deadline = t0 + 10000000;
            send(FD, out, 16, MSG_NOSIGNAL);
            while (!(got_m && got_s)) {
                struct pollfd p = {FD, POLLIN, 0};
                int64_t left = deadline - now_ns();
                uint32_t id;
                if (left <= 0 || poll(&p, 1, (int)(left / 1000000) + 1) <= 0)
                    break;
                if (recv(FD, f, sizeof f, MSG_DONTWAIT) != 16)
                    continue;
                memcpy(&id, f, 4);
                got_m |= id == m;
                got_s |= id == s;
            }
            rtt[i] = got_m && got_s ? now_ns() - t0 : -1;
        }
        for (i = 0; i < n; i++)
            printf("%lld\n", (long long)rtt[i]);
        free(rtt);
        return 0;
    }
    return 2;
}
