/* ecat_echo.c - the baseline of bench_ecat.py: every EtherCAT frame that arrives on the
 * interface is sent straight back, unchanged, from a SCHED_FIFO thread that waits as the
 * emulator's does (poll with a 1 ms timeout, then a non-blocking recv).  What the veth pair
 * and the kernel cost a round trip, without any slave processing.
 *   gcc -O2 -o ecat_echo bench/ecat_echo.c && ./ecat_echo IFNAME
 */
#define _GNU_SOURCE
#include <arpa/inet.h>
#include <linux/if_packet.h>
#include <net/ethernet.h>
#include <net/if.h>
#include <poll.h>
#include <sched.h>
#include <stdio.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/socket.h>
#include <unistd.h>

int main(int argc, char **argv)
{
    unsigned char buf[1600];
    struct sockaddr_ll a;
    struct sched_param sp = {.sched_priority = 80};
    int fd;
    if (argc != 2) {
        fprintf(stderr, "usage: ecat_echo IFNAME\n");
        return 2;
    }
    fd = socket(AF_PACKET, SOCK_RAW, htons(0x88A4));
    if (fd < 0) {
        perror("socket");
        return 1;
    }
    memset(&a, 0, sizeof a);
    a.sll_family = AF_PACKET;
    a.sll_protocol = htons(0x88A4);
    a.sll_ifindex = (int)if_nametoindex(argv[1]);
    if (!a.sll_ifindex || bind(fd, (struct sockaddr *)&a, sizeof a) < 0) {
        perror("bind");
        return 1;
    }
    mlockall(MCL_CURRENT | MCL_FUTURE);
    sched_setscheduler(0, SCHED_FIFO, &sp); /* as the emulator's thread; best effort */
    fprintf(stderr, "ecat_echo: on %s\n", argv[1]);
    for (;;) {
        struct pollfd p = {.fd = fd, .events = POLLIN};
        ssize_t n;
        if (poll(&p, 1, 1) <= 0)
            continue;
        n = recv(fd, buf, sizeof buf, MSG_DONTWAIT);
        if (n <= 0)
            continue;
        buf[6] |= 0x02; /* as an ESC marks the source MAC on the way back */
        if (send(fd, buf, (size_t)n, 0) < 0)
            perror("send");
    }
}
