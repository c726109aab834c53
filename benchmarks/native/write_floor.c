// An experiment, not the product's write path: what a *compiled* commit reaches on this machine, so that the
// PUT targets of benchmarks/serving.py can be read against the best an app could do (benchmarks/write_floor.py).
//
// It does the work a tile commit needs and nothing the product adds (no auth, limits, quarantine, recovery,
// commit-log fields, deltas), in C, one thread per connection:
//   the body: from a file the nginx front stored (X-NMP-Body-File, as `make serve`), or the request itself;
//   size and finite check (float16 exponent bits), SHA-256 (OpenSSL), zstd level -1 (libzstd);
//   write into a slot (an empty file made ahead, its name already durable) and fsync it;
//   group commit: the first waiting writer leads; BEGIN, per write the head's ETag against If-Match, INSERT the
//   commit, UPSERT the head, COMMIT, fdatasync of the WAL (synchronous=NORMAL), as the local store does;
//   publish: link the slot as the version object, rename it over the tile's chunk; answer 200 + ETag (or 412).
// CW_SKIP (diagnostic): 'h' no hash and no zstd, 'f' no slot fsync, 'w' no WAL fdatasync, 'p' no publish.
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <inttypes.h>
#include <openssl/evp.h>
#include <pthread.h>
#include <signal.h>
#include <sqlite3.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/stat.h>
#include <sys/un.h>
#include <netinet/in.h>
#include <arpa/inet.h>
#include <unistd.h>

// libzstd's four functions, declared here: Debian's libzstd1 has the library, its header is in libzstd-dev
size_t ZSTD_compressBound(size_t);
void *ZSTD_createCCtx(void);
size_t ZSTD_compressCCtx(void *, void *, size_t, const void *, size_t, int);
unsigned ZSTD_isError(size_t);

#define TILE (32 * 128 * 128 * 2)
static const char *root;
static const char *skip = "";
static sqlite3 *db;
static char wal_path[4096];
static long next_slot;
static pthread_mutex_t slot_mu = PTHREAD_MUTEX_INITIALIZER;

typedef struct req {
  int tx, ty;
  char if_match[64], etag[64], current[64], sha[65];
  long slot;
  int status;  // 0 pending, 200, 412
  struct req *next;
} req;

static pthread_mutex_t mu = PTHREAD_MUTEX_INITIALIZER;
static pthread_cond_t cv = PTHREAD_COND_INITIALIZER;
static req *queue;
static int leading;
static int64_t version_seq;

static void die(const char *what) {
  perror(what);
  exit(1);
}

static void commit_group(req *g) {
  sqlite3_exec(db, "BEGIN IMMEDIATE", 0, 0, 0);
  sqlite3_stmt *sel, *ins, *up;
  sqlite3_prepare_v2(db, "SELECT etag FROM heads WHERE tx=? AND ty=?", -1, &sel, 0);
  sqlite3_prepare_v2(db, "INSERT INTO commits(tx,ty,base,etag,sha,slot) VALUES(?,?,?,?,?,?)", -1, &ins, 0);
  sqlite3_prepare_v2(db, "INSERT INTO heads(tx,ty,etag) VALUES(?,?,?) ON CONFLICT(tx,ty) DO UPDATE SET etag=excluded.etag",
                     -1, &up, 0);
  for (req *r = g; r; r = r->next) {
    sqlite3_bind_int(sel, 1, r->tx);
    sqlite3_bind_int(sel, 2, r->ty);
    const char *cur = "";
    char curbuf[64] = "";
    if (sqlite3_step(sel) == SQLITE_ROW) {
      snprintf(curbuf, sizeof curbuf, "%s", (const char *)sqlite3_column_text(sel, 0));
      cur = curbuf;
    }
    sqlite3_reset(sel);
    if (strcmp(cur, r->if_match) != 0) {
      r->status = 412;
      snprintf(r->current, sizeof r->current, "%s", cur);
      continue;
    }
    snprintf(r->etag, sizeof r->etag, "%" PRId64 "-%.16s", ++version_seq, r->sha);
    sqlite3_bind_int(ins, 1, r->tx);
    sqlite3_bind_int(ins, 2, r->ty);
    sqlite3_bind_text(ins, 3, cur, -1, SQLITE_TRANSIENT);
    sqlite3_bind_text(ins, 4, r->etag, -1, SQLITE_STATIC);
    sqlite3_bind_text(ins, 5, r->sha, -1, SQLITE_STATIC);
    sqlite3_bind_int64(ins, 6, r->slot);
    if (sqlite3_step(ins) != SQLITE_DONE) die("insert");
    sqlite3_reset(ins);
    sqlite3_bind_int(up, 1, r->tx);
    sqlite3_bind_int(up, 2, r->ty);
    sqlite3_bind_text(up, 3, r->etag, -1, SQLITE_STATIC);
    if (sqlite3_step(up) != SQLITE_DONE) die("upsert");
    sqlite3_reset(up);
    r->status = 200;
  }
  sqlite3_finalize(sel);
  sqlite3_finalize(ins);
  sqlite3_finalize(up);
  if (sqlite3_exec(db, "COMMIT", 0, 0, 0) != SQLITE_OK) die("commit");
  int fd = strchr(skip, 'w') ? -1 : open(wal_path, O_RDONLY);
  if (fd >= 0) {
    fdatasync(fd);
    close(fd);
  }
}

static void submit(req *r) {  // group commit: the first waiter leads every group until the queue is empty
  pthread_mutex_lock(&mu);
  r->next = queue;
  queue = r;
  while (r->status == 0) {
    if (!leading) {
      leading = 1;
      while (queue) {
        req *g = queue;
        queue = NULL;
        pthread_mutex_unlock(&mu);
        commit_group(g);
        pthread_mutex_lock(&mu);
        pthread_cond_broadcast(&cv);
      }
      leading = 0;
    } else {
      pthread_cond_wait(&cv, &mu);
    }
  }
  pthread_mutex_unlock(&mu);
}

static int handle(char *head, char *out, void *cctx, unsigned char *payload, unsigned char *zbuf, size_t zcap, ssize_t inline_n) {
  req r = {0};
  char path[4096] = "";
  if (sscanf(head, "PUT /v1/maps/bench/tiles/%d/%d", &r.tx, &r.ty) != 2) return sprintf(out, "HTTP/1.1 404 Not Found\r\nContent-Length: 0\r\n\r\n");
  char *h = strcasestr(head, "\r\nIf-Match: ");
  if (h) sscanf(h + 12, "\"%63[^\"]\"", r.if_match);
  ssize_t n = inline_n, got;
  int fd;
  if (n < 0) {
    h = strcasestr(head, "\r\nX-NMP-Body-File: ");
    if (!h || sscanf(h + 19, "%4095[^\r]", path) != 1) return sprintf(out, "HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\n\r\n");
    fd = open(path, O_RDONLY);
    if (fd < 0) return sprintf(out, "HTTP/1.1 500 No Body\r\nContent-Length: 0\r\n\r\n");
    n = 0;
    while (n < TILE + 1 && (got = read(fd, payload + n, TILE + 1 - n)) > 0) n += got;
    close(fd);
  }
  if (n != TILE) return sprintf(out, "HTTP/1.1 422 Unprocessable\r\nContent-Length: 0\r\n\r\n");
  const uint16_t *half = (const uint16_t *)payload;
  unsigned bad = 0;
  for (size_t i = 0; i < TILE / 2; i++) bad |= (half[i] & 0x7c00) == 0x7c00;
  if (bad) return sprintf(out, "HTTP/1.1 422 Unprocessable\r\nContent-Length: 0\r\n\r\n");
  unsigned char md[32];
  if (!strchr(skip, 'h')) EVP_Digest(payload, TILE, md, NULL, EVP_sha256(), NULL); else memset(md, 7, 32);
  for (int i = 0; i < 32; i++) sprintf(r.sha + 2 * i, "%02x", md[i]);
  size_t zn = strchr(skip, 'h') ? (memcpy(zbuf, payload, TILE), TILE) : ZSTD_compressCCtx(cctx, zbuf, zcap, payload, TILE, -1);
  if (ZSTD_isError(zn)) die("zstd");
  pthread_mutex_lock(&slot_mu);
  r.slot = next_slot++;
  pthread_mutex_unlock(&slot_mu);
  char slot[4096];
  snprintf(slot, sizeof slot, "%s/slots/%ld", root, r.slot);
  fd = open(slot, O_WRONLY);
  if (fd < 0) die("slot");
  if (write(fd, zbuf, zn) != (ssize_t)zn) die("write");
  if (!strchr(skip, 'f')) fsync(fd);
  close(fd);
  submit(&r);
  if (r.status == 412) {
    unlink(slot);
    return sprintf(out, "HTTP/1.1 412 Precondition Failed\r\nETag: \"%s\"\r\nContent-Length: 0\r\n\r\n", r.current);
  }
  if (strchr(skip, 'p')) return sprintf(out, "HTTP/1.1 200 OK\r\nETag: \"%s\"\r\nContent-Length: 0\r\n\r\n", r.etag);
  char obj[4096], chunk[4096];
  snprintf(obj, sizeof obj, "%s/objects/%d.%d/%s", root, r.tx, r.ty, r.etag);
  snprintf(chunk, sizeof chunk, "%s/chunks/%d.%d", root, r.tx, r.ty);
  if (link(slot, obj) != 0 && errno == ENOENT) {
    char dir[4096];
    snprintf(dir, sizeof dir, "%s/objects/%d.%d", root, r.tx, r.ty);
    mkdir(dir, 0755);
    if (link(slot, obj) != 0) die("link");
  }
  rename(slot, chunk);
  return sprintf(out, "HTTP/1.1 200 OK\r\nETag: \"%s\"\r\nContent-Length: 0\r\n\r\n", r.etag);
}

static void *serve(void *arg) {
  int c = (int)(intptr_t)arg;
  char buf[65536], out[512];
  unsigned char *payload = malloc(TILE + 1);
  size_t zcap = ZSTD_compressBound(TILE);
  unsigned char *zbuf = malloc(zcap);
  void *cctx = ZSTD_createCCtx();
  size_t have = 0;
  for (;;) {
    char *end;
    while (!(end = memmem(buf, have, "\r\n\r\n", 4))) {
      ssize_t n = read(c, buf + have, sizeof buf - 1 - have);
      if (n <= 0) goto done;
      have += n;
    }
    *end = 0;
    size_t used = end + 4 - buf;
    ssize_t clen = -1;
    char *cl = strcasestr(buf, "\r\nContent-Length: ");
    if (cl) clen = atol(cl + 18);
    if (clen > 0) {  // the body in the request: what is buffered, then the rest straight into the payload
      if (clen > TILE + 1) goto done;
      size_t have_body = have - used < (size_t)clen ? have - used : (size_t)clen;
      memcpy(payload, end + 4, have_body);
      while ((ssize_t)have_body < clen) {
        ssize_t n = read(c, payload + have_body, clen - have_body);
        if (n <= 0) goto done;
        have_body += n;
      }
      used += have - used < (size_t)clen ? have - used : (size_t)clen;
    } else clen = -1;
    int len = handle(buf, out, cctx, payload, zbuf, zcap, clen);
    if (write(c, out, len) != len) goto done;
    memmove(buf, buf + used, have - used);
    have -= used;
  }
done:
  close(c);
  free(payload);
  free(zbuf);
  return NULL;
}

int main(int argc, char **argv) {
  if (argc != 4) return fprintf(stderr, "usage: write_floor ROOT (SOCKET | tcp:PORT) SLOTS\n"), 2;
  root = argv[1];
  signal(SIGPIPE, SIG_IGN);  // a load generator that hangs up mid-answer must not end the process
  if (getenv("CW_SKIP")) skip = getenv("CW_SKIP");
  long slots = atol(argv[3]);
  char p[4096];
  snprintf(p, sizeof p, "%s/meta.db", root);
  snprintf(wal_path, sizeof wal_path, "%s/meta.db-wal", root);
  if (sqlite3_open(p, &db) != SQLITE_OK) die("sqlite");
  sqlite3_exec(db,
               "PRAGMA journal_mode=WAL; PRAGMA synchronous=NORMAL;"
               "CREATE TABLE IF NOT EXISTS heads(tx INT, ty INT, etag TEXT, PRIMARY KEY(tx, ty));"
               "CREATE TABLE IF NOT EXISTS commits(seq INTEGER PRIMARY KEY, tx INT, ty INT, base TEXT, etag TEXT,"
               " sha TEXT, slot INT)",
               0, 0, 0);
  snprintf(p, sizeof p, "%s/slots", root);  // slots made ahead, their names durable (one folder fsync)
  mkdir(p, 0755);
  for (long i = 0; i < slots; i++) {
    char s[4096];
    snprintf(s, sizeof s, "%s/slots/%ld", root, i);
    close(open(s, O_CREAT | O_WRONLY, 0644));
  }
  int d = open(p, O_RDONLY);
  fsync(d);
  close(d);
  snprintf(p, sizeof p, "%s/objects", root);
  mkdir(p, 0755);
  snprintf(p, sizeof p, "%s/chunks", root);
  mkdir(p, 0755);
  int s;
  if (!strncmp(argv[2], "tcp:", 4)) {  // wrk straight to this process, no front
    s = socket(AF_INET, SOCK_STREAM, 0);
    int one = 1;
    setsockopt(s, SOL_SOCKET, SO_REUSEADDR, &one, sizeof one);
    struct sockaddr_in a = {.sin_family = AF_INET, .sin_port = htons(atoi(argv[2] + 4)), .sin_addr.s_addr = htonl(0x7f000001)};
    if (bind(s, (struct sockaddr *)&a, sizeof a) || listen(s, 128)) die("listen");
  } else {
    s = socket(AF_UNIX, SOCK_STREAM, 0);
    struct sockaddr_un a = {.sun_family = AF_UNIX};
    snprintf(a.sun_path, sizeof a.sun_path, "%s", argv[2]);
    unlink(argv[2]);
    if (bind(s, (struct sockaddr *)&a, sizeof a) || listen(s, 128)) die("listen");
    chmod(argv[2], 0777);
  }
  fprintf(stderr, "ready\n");
  for (;;) {
    int c = accept(s, NULL, NULL);
    if (c < 0) continue;
    pthread_t t;
    pthread_create(&t, NULL, serve, (void *)(intptr_t)c);
    pthread_detach(t);
  }
}
