/* ecat_emu_thread.c - the emulated segment on a network interface: an AF_PACKET socket for
 * EtherType 0x88A4 and a thread (no Python, no GIL) that receives each frame, runs it
 * through bl_ecat_emu_frame and sends it back, as the last slave of a line returns it to the
 * master.  Between frames (a 1 ms poll, or a wake-up when Python queues a command) it applies
 * the commands and runs the watchdogs.  open/start/stop/close are not RT-safe; the thread's
 * loop is (its buffer is on its stack; poll, recv and send do not allocate).
 */
#define _GNU_SOURCE
#include <arpa/inet.h>
#include <errno.h>
#include <linux/if_packet.h>
#include <net/ethernet.h>
#include <net/if.h>
#include <poll.h>
#include <pthread.h>
#include <sched.h>
#include <string.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

#include "ecat_emu.h"
#include "ecat_pdo.h"

#ifndef PACKET_IGNORE_OUTGOING
#define PACKET_IGNORE_OUTGOING 23
#endif

int bl_ecat_emu_open(bl_ecat_emu *E, const char *ifname, const char **why)
{
    struct sockaddr_ll sll;
    struct packet_mreq mr;
    int fd, one = 1, idx;
    if (E->fd >= 0) {
        *why = "already open";
        return -EBUSY;
    }
    idx = (int)if_nametoindex(ifname);
    if (!idx) {
        *why = "no such interface";
        return -errno;
    }
    fd = socket(AF_PACKET, SOCK_RAW | SOCK_CLOEXEC, htons(BL_ECAT_ETHERTYPE));
    if (fd < 0) {
        *why = "socket(AF_PACKET) failed (needs CAP_NET_RAW)";
        return -errno;
    }
    memset(&sll, 0, sizeof sll);
    sll.sll_family = AF_PACKET;
    sll.sll_protocol = htons(BL_ECAT_ETHERTYPE);
    sll.sll_ifindex = idx;
    if (bind(fd, (struct sockaddr *)&sll, sizeof sll) < 0) {
        int err = errno;
        close(fd);
        *why = "bind to the interface failed";
        return -err;
    }
    /* its own answers must not come back to it (Linux 4.20+; older kernels: pkttype below) */
    (void)setsockopt(fd, SOL_PACKET, PACKET_IGNORE_OUTGOING, &one, sizeof one);
    /* frames for any destination address: an ESC does not look at MAC addresses */
    memset(&mr, 0, sizeof mr);
    mr.mr_ifindex = idx;
    mr.mr_type = PACKET_MR_PROMISC;
    (void)setsockopt(fd, SOL_PACKET, PACKET_ADD_MEMBERSHIP, &mr, sizeof mr);
    E->fd = fd;
    E->ifindex = idx;
    return 0;
}

void bl_ecat_emu_close(bl_ecat_emu *E)
{
    bl_ecat_emu_stop(E);
    if (E->fd >= 0)
        close(E->fd);
    E->fd = -1;
}

void bl_ecat_sleep_until(int64_t t_ns)
{
    struct timespec ts;
    ts.tv_sec = t_ns / 1000000000;
    ts.tv_nsec = t_ns % 1000000000;
    while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL) == EINTR)
        ;
}

static void *emu_thread(void *arg)
{
    bl_ecat_emu *E = (bl_ecat_emu *)arg;
    uint8_t buf[BL_EMU_FRAME_MAX + 64];
    struct pollfd pfd[2];
    pfd[0].fd = E->fd;
    pfd[0].events = POLLIN;
    pfd[1].fd = E->wake_fd;
    pfd[1].events = POLLIN;
    while (!atomic_load_explicit(&E->stop, memory_order_acquire)) {
        int r = poll(pfd, 2, 1);
        int64_t now = bl_ecat_now_ns();
        if (r > 0 && (pfd[1].revents & POLLIN)) {
            uint64_t v;
            (void)!read(E->wake_fd, &v, sizeof v);
        }
        for (;;) {
            struct sockaddr_ll from;
            socklen_t fl = sizeof from;
            ssize_t n =
                recvfrom(E->fd, buf, sizeof buf, MSG_DONTWAIT, (struct sockaddr *)&from, &fl);
            int64_t delay;
            int out;
            if (n < 0) {
                if (errno != EAGAIN && errno != EWOULDBLOCK && errno != EINTR)
                    BL_EMU_BUMP(E->recv_errors);
                break;
            }
            if (from.sll_pkttype == PACKET_OUTGOING)
                continue;
            now = bl_ecat_now_ns();
            bl_ecat_emu_lock(E);
            out = bl_ecat_emu_frame(E, buf, (size_t)n, now, &delay);
            bl_ecat_emu_unlock(E);
            if (out <= 0)
                continue;
            if (delay > 0)
                bl_ecat_sleep_until(now + delay);
            if (send(E->fd, buf, (size_t)out, 0) == out)
                BL_EMU_BUMP(E->sent);
            else
                BL_EMU_BUMP(E->send_errors);
        }
        bl_ecat_emu_lock(E);
        bl_ecat_emu_idle(E, now);
        bl_ecat_emu_unlock(E);
    }
    return NULL;
}

int bl_ecat_emu_start(bl_ecat_emu *E)
{
    int rc, fifo;
    if (E->thread_started)
        return EBUSY;
    if (E->fd < 0)
        return EBADF;
    atomic_store(&E->stop, 0);
    rc = bl_thread_start(&E->thread, E->priority, emu_thread, E, &fifo);
    atomic_store(&E->priority_ok, fifo);
    if (rc == 0)
        E->thread_started = 1;
    return rc;
}

void bl_ecat_emu_stop(bl_ecat_emu *E)
{
    uint64_t one = 1;
    if (!E->thread_started)
        return;
    atomic_store_explicit(&E->stop, 1, memory_order_release);
    (void)!write(E->wake_fd, &one, sizeof one);
    pthread_join(E->thread, NULL);
    E->thread_started = 0;
}
