// nhcodegen runtime: C interface over IPOPT's IpoptApplication (see nhmpc_ipopt.h).
// No exception crosses the C boundary: every entry point catches and maps to a status.
#include "nhmpc_ipopt.h"

// IPOPT 3.11's installed headers expect the configure results of its own build
// (IpSmartPtr.hpp: "don't have header file for stddef" otherwise); 3.14 ignores these.
#ifndef HAVE_CSTDDEF
#define HAVE_CSTDDEF
#endif
#ifndef HAVE_CMATH
#define HAVE_CMATH
#endif

#include <chrono>
#include <cmath>
#include <cstring>
#include <dlfcn.h>
#include <ctime>
#include <mutex>
#include <new>
#include <stdexcept>
#include <string>
#include <cctype>
#include <cstdint>
#include <iterator>
#include <vector>
#include <algorithm>

#include "IpIpoptApplication.hpp"
#include "IpTNLP.hpp"
#include "nhmpc_kkt.h"
#include "nhmpc_runtime.h"

// IPOPT 3.11's HSL loader takes MA27's routines as function pointers: nhcodegen's KKT
// solver (nhmpc_kkt.c) plugs in there. IPOPT builds without the loader keep MUMPS only.
#if defined(__has_include)
#if __has_include("HSLLoader.h")
#include "HSLLoader.h"
#define NHMPC_HAVE_KKT_SOLVER 1
#endif
#endif

namespace {

using Ipopt::Index;
using Ipopt::Number;

class CallbackTNLP : public Ipopt::TNLP {
public:
    CallbackTNLP(const nhmpc_nlp &nlp, void *user) : nlp_(nlp), user_(user) {}

    // in/out buffers of the current solve
    double *x = nullptr, *mult_g = nullptr, *z_l = nullptr, *z_u = nullptr;
    double objective = NAN;
    int iterations = 0;
    // Time limits of one solve, enforced here: IPOPT 3.11 measures max_cpu_time from the
    // creation of its data (not from each ReOptimizeTNLP) and has no max_wall_time.
    double cpu_limit = 0.0, wall_limit = 0.0;  // seconds, 0 = none
    std::clock_t cpu_start = 0;
    nhmpc_time_checks *checks = nullptr;  // the caller's, for the current solve
    bool timed_out = false;
    double callback_seconds = 0.0;  // wall time inside the NLP callbacks this solve

    // one NLP callback, timed (a steady_clock read is ~20 ns, a callback microseconds)
    template <class F>
    bool timed(F call) {
        const auto t0 = std::chrono::steady_clock::now();
        const bool ok = call() != 0;
        callback_seconds += std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
        return ok;
    }

    void start_clock(nhmpc_time_checks *solve_checks) {
        cpu_start = std::clock();
        checks = solve_checks;
        timed_out = false;
        callback_seconds = 0.0;
    }

    // one check of the limits: its time is recorded before the decision
    bool out_of_time() {
        const double now = nhmpc_wall_time();
        checks->longest_gap = std::fmax(checks->longest_gap, now - checks->last_check);
        checks->last_check = now;
        if (cpu_limit > 0.0 && double(std::clock() - cpu_start) / CLOCKS_PER_SEC > cpu_limit) return true;
        return wall_limit > 0.0 && now - checks->origin > wall_limit;
    }

    bool get_nlp_info(Index &n, Index &m, Index &nnz_jac_g, Index &nnz_h_lag, IndexStyleEnum &index_style) override {
        n = nlp_.n;
        m = nlp_.m;
        nnz_jac_g = nlp_.nnz_jac;
        nnz_h_lag = nlp_.nnz_hess;
        index_style = C_STYLE;
        return true;
    }

    bool get_bounds_info(Index n, Number *x_l, Number *x_u, Index m, Number *g_l, Number *g_u) override {
        std::memcpy(x_l, nlp_.x_l, sizeof(double) * n);
        std::memcpy(x_u, nlp_.x_u, sizeof(double) * n);
        std::memcpy(g_l, nlp_.g_l, sizeof(double) * m);
        std::memcpy(g_u, nlp_.g_u, sizeof(double) * m);
        return true;
    }

    bool get_starting_point(Index n, bool init_x, Number *x0, bool init_z, Number *zl0, Number *zu0, Index m,
                            bool init_lambda, Number *lambda0) override {
        if (init_x) std::memcpy(x0, x, sizeof(double) * n);
        if (init_z) {
            std::memcpy(zl0, z_l, sizeof(double) * n);
            std::memcpy(zu0, z_u, sizeof(double) * n);
        }
        if (init_lambda) std::memcpy(lambda0, mult_g, sizeof(double) * m);
        return true;
    }

    bool eval_f(Index, const Number *xv, bool, Number &obj) override { return timed([&] { return nlp_.eval_f(user_, xv, &obj); }); }

    bool eval_grad_f(Index, const Number *xv, bool, Number *grad) override { return timed([&] { return nlp_.eval_grad_f(user_, xv, grad); }); }

    bool eval_g(Index, const Number *xv, bool, Index, Number *g) override { return timed([&] { return nlp_.eval_g(user_, xv, g); }); }

    bool eval_jac_g(Index, const Number *xv, bool, Index, Index nele, Index *iRow, Index *jCol, Number *values) override {
        if (values == nullptr) {
            for (Index k = 0; k < nele; ++k) {
                iRow[k] = nlp_.jac_row[k];
                jCol[k] = nlp_.jac_col[k];
            }
            return true;
        }
        return timed([&] { return nlp_.eval_jac_g(user_, xv, values); });
    }

    bool eval_h(Index, const Number *xv, bool, Number obj_factor, Index, const Number *lambda, bool, Index nele,
                Index *iRow, Index *jCol, Number *values) override {
        if (values == nullptr) {
            for (Index k = 0; k < nele; ++k) {
                iRow[k] = nlp_.hess_row[k];
                jCol[k] = nlp_.hess_col[k];
            }
            return true;
        }
        return timed([&] { return nlp_.eval_h(user_, xv, obj_factor, lambda, values); });
    }

    bool intermediate_callback(Ipopt::AlgorithmMode, Index iter, Number, Number, Number, Number, Number, Number, Number,
                               Number, Index, const Ipopt::IpoptData *, Ipopt::IpoptCalculatedQuantities *) override {
        iterations = iter;
        if (out_of_time()) {
            timed_out = true;
            return false;  // IPOPT stops at once (User_Requested_Stop); reported as a time-out
        }
        return true;
    }

    void finalize_solution(Ipopt::SolverReturn, Index n, const Number *xv, const Number *zl, const Number *zu, Index m,
                           const Number *, const Number *lambda, Number obj_value, const Ipopt::IpoptData *,
                           Ipopt::IpoptCalculatedQuantities *) override {
        std::memcpy(x, xv, sizeof(double) * n);
        std::memcpy(z_l, zl, sizeof(double) * n);
        std::memcpy(z_u, zu, sizeof(double) * n);
        std::memcpy(mult_g, lambda, sizeof(double) * m);
        objective = obj_value;
    }

private:
    nhmpc_nlp nlp_;
    void *user_;
};

}  // namespace

namespace {

// IPOPT 3.11 initialises every algorithm object again at each ReOptimizeTNLP, and each reads its
// options again: some 180 lookups a solve, each of which lowercases copies of the name and
// searches two maps (about 2 300 instructions). The answers change only when an option does, so
// a handle remembers them: the lookups of IPOPT during the handle's solves (the overrides at the
// end of this file) are answered from here, and every change the adapter makes to the handle's
// options forgets that option.
class OptionMemo {
public:
    enum Kind : unsigned char { kString, kEnum, kBool, kNumber, kInteger };
    struct Answer {
        bool found = false;  // what IPOPT's lookup returned: the option was set, not defaulted
        std::string text;
        Index integer = 0;  // integer and enum values
        bool boolean = false;
        Number number = 0.0;
    };

    const Answer *find(Kind kind, const std::string &tag, const std::string &prefix) const {
        for (std::size_t slot = hash(kind, tag, prefix) & kMask;; slot = (slot + 1) & kMask) {
            const int k = slots_[slot];
            if (k < 0) return nullptr;
            const Entry &e = entries_[static_cast<std::size_t>(k)];
            if (e.kind == kind && e.tag == tag && e.prefix == prefix) return e.valid ? &e.answer : nullptr;
        }
    }

    void store(Kind kind, const std::string &tag, const std::string &prefix, const Answer &answer) {
        std::size_t slot = hash(kind, tag, prefix) & kMask;
        for (;; slot = (slot + 1) & kMask) {
            const int k = slots_[slot];
            if (k < 0) break;
            Entry &e = entries_[static_cast<std::size_t>(k)];
            if (e.kind == kind && e.tag == tag && e.prefix == prefix) {
                e.answer = answer;
                e.valid = true;
                return;
            }
        }
        if (entries_.size() >= kCapacity) return;  // full: later lookups go to IPOPT
        entries_.push_back(Entry{kind, tag, prefix, lowercase_name(tag), true, answer});  // may throw: before the slot
        slots_[slot] = static_cast<int>(entries_.size() - 1);
    }

    // An option changed: forget its answers under every prefix (IPOPT's names are case-insensitive).
    void forget(const std::string &name) {
        const std::string changed = lowercase_name(name);
        for (Entry &e : entries_)
            if (e.name == changed) e.valid = false;
    }

    void clear() {
        entries_.clear();
        std::fill(std::begin(slots_), std::end(slots_), -1);
    }

    OptionMemo() { clear(); }

private:
    static constexpr std::size_t kSlots = 1024, kMask = kSlots - 1, kCapacity = kSlots / 2;
    struct Entry {
        Kind kind;
        std::string tag, prefix;
        std::string name;  // the option's name: lowercase, without a prefix
        bool valid;
        Answer answer;
    };

    static std::size_t hash(Kind kind, const std::string &tag, const std::string &prefix) {
        std::uint64_t h = 1469598103934665603ull ^ kind;  // FNV-1a
        for (const char c : tag) h = (h ^ static_cast<unsigned char>(c)) * 1099511628211ull;
        h = (h ^ 0xffu) * 1099511628211ull;
        for (const char c : prefix) h = (h ^ static_cast<unsigned char>(c)) * 1099511628211ull;
        return static_cast<std::size_t>(h ^ (h >> 29));
    }

    static std::string lowercase_name(const std::string &tag) {
        std::string name = tag.substr(tag.rfind('.') == std::string::npos ? 0 : tag.rfind('.') + 1);
        for (char &c : name) c = static_cast<char>(std::tolower(static_cast<unsigned char>(c)));
        return name;
    }

    std::vector<Entry> entries_;
    int slots_[kSlots];
};

}  // namespace

// the handle whose IPOPT run this thread is inside (IPOPT's timers and option lookups, below)
struct nhmpc_ipopt;
static thread_local nhmpc_ipopt *solving = nullptr;

// Debian's MUMPS (sequential build, still selectable) keeps global state and is not
// thread-safe, and the KKT solver's pivot-order hint (nhmpc_kkt_set_order) is process-wide:
// every IPOPT solve in the process takes this lock, so handles used from several threads
// give the same results as sequential use (serialised, not parallel).
static std::mutex solve_lock;

struct nhmpc_ipopt {
    Ipopt::SmartPtr<Ipopt::IpoptApplication> app;
    Ipopt::SmartPtr<CallbackTNLP> tnlp;
    nhmpc_nlp nlp;
    void *user = nullptr;
    bool solved_once = false;
    bool own_kkt_solver = false;
    double cold_mu = 0.1;  // IPOPT's mu_init for solves from scratch (its default)
    double warm_mu = 0.0;  // mu_init for solves from the last duals; 0: the same as cold
    int max_iter = 3000;   // IPOPT's max_iter as last set (its default until then)
    // the same NLP without its last rows (the tail bounds), solved first when lazy (see nhmpc.h)
    nhmpc_ipopt *relaxed = nullptr;
    bool lazy = false, rows_needed = false;
    OptionMemo memo;  // IPOPT's option lookups during this handle's solves
    ~nhmpc_ipopt() { delete relaxed; }
};

struct InsideSolve {
    explicit InsideSolve(nhmpc_ipopt *s) { solving = s; }
    ~InsideSolve() { solving = nullptr; }
};

namespace {

// Rows of IPOPT's augmented system: free variables, then slacks, equality and inequality
// multipliers (IPOPT 3.11 removes variables with equal bounds and splits g by g_l == g_u).
// Returns whether the generated pivot order has the augmented system's dimension.
bool announce_kkt_classes(const nhmpc_nlp &nlp) {
    int n_x = 0, n_c = 0;
    for (int i = 0; i < nlp.n; ++i) n_x += nlp.x_l[i] != nlp.x_u[i];
    for (int j = 0; j < nlp.m; ++j) n_c += nlp.g_l[j] == nlp.g_u[j];
    nhmpc_kkt_set_classes(n_x, n_c, nlp.m - n_c);
    nhmpc_kkt_set_order(nlp.kkt_order, nlp.kkt_dim);
    return nlp.kkt_order != nullptr && nlp.kkt_dim == n_x + 2 * (nlp.m - n_c) + n_c;
}

// Every change to a handle's IPOPT options goes through these, so that its memo forgets the option.
bool set_option(nhmpc_ipopt *s, const char *name, const char *value) {
    s->memo.forget(name);
    return s->app->Options()->SetStringValue(name, value);
}

bool set_option(nhmpc_ipopt *s, const char *name, double value) {
    s->memo.forget(name);
    return s->app->Options()->SetNumericValue(name, value);
}

bool set_option(nhmpc_ipopt *s, const char *name, int value) {
    s->memo.forget(name);
    return s->app->Options()->SetIntegerValue(name, value);
}

// IPOPT's Initialize may read an options file: the memo starts again
bool initialize(nhmpc_ipopt *s) {
    s->memo.clear();
    return s->app->Initialize("") == Ipopt::Solve_Succeeded;
}

// The next solve analyses the NLP's structure again, as the first one did: after a new linear
// solver, and after a reset (ReOptimizeTNLP keeps what IPOPT derived at the first solve, the NLP
// scaling among it).
void forget_structure(nhmpc_ipopt *s) {
    if (s->solved_once) {
        set_option(s, "warm_start_same_structure", "no");
        s->solved_once = false;
    }
}

bool select_kkt_solver(nhmpc_ipopt *s, bool own) {
#ifdef NHMPC_HAVE_KKT_SOLVER
    if (own) {  // LSL_setMA27 is called under the solve lock, before the first solve
        if (!(set_option(s, "linear_solver", "ma27") && set_option(s, "linear_system_scaling", "none") &&
              set_option(s, "ma27_la_init_factor", 1.0) && set_option(s, "ma27_liw_init_factor", 1.0)))
            return false;
    }
#else
    if (own) return false;
#endif
    if (!own && !(set_option(s, "linear_solver", "mumps") && set_option(s, "linear_system_scaling", "none")))
        return false;
    forget_structure(s);
    s->own_kkt_solver = own;
    return true;
}

}  // namespace

extern "C" {

nhmpc_ipopt *nhmpc_ipopt_create(const nhmpc_nlp *nlp, void *user) {
    if (nlp == nullptr) return nullptr;
    nhmpc_ipopt *s = nullptr;
    try {
        s = new nhmpc_ipopt;
        s->app = new Ipopt::IpoptApplication();
        s->tnlp = new CallbackTNLP(*nlp, user);
        s->nlp = *nlp;
        s->user = user;
        // silent by default: the console journal takes print_level when Initialize runs
        set_option(s, "print_level", 0);
        set_option(s, "sb", "yes");
        if (!initialize(s)) {
            delete s;
            return nullptr;
        }
#ifdef NHMPC_HAVE_KKT_SOLVER
        select_kkt_solver(s, true);
#endif
        return s;
    } catch (...) {
        delete s;
        return nullptr;
    }
}

void nhmpc_ipopt_free(nhmpc_ipopt *s) {
    try {
        delete s;
    } catch (...) {
    }
}

int nhmpc_ipopt_set_int(nhmpc_ipopt *s, const char *name, int value) {
    if (s == nullptr || name == nullptr) return 0;
    if (s->relaxed != nullptr && !nhmpc_ipopt_set_int(s->relaxed, name, value)) return 0;
    try {
        if (!set_option(s, name, value)) return 0;
        if (std::strcmp(name, "max_iter") == 0) s->max_iter = value;
        // the console journal reads print_level only in Initialize
        if (std::strcmp(name, "print_level") == 0) return initialize(s) ? 1 : 0;
        return 1;
    } catch (...) {
        return 0;
    }
}

int nhmpc_ipopt_set_num(nhmpc_ipopt *s, const char *name, double value) {
    if (s == nullptr || name == nullptr) return 0;
    if (s->relaxed != nullptr && !nhmpc_ipopt_set_num(s->relaxed, name, value)) return 0;
    try {
        if (!set_option(s, name, value)) return 0;
        if (std::strcmp(name, "mu_init") == 0) s->cold_mu = value;
        return 1;
    } catch (...) {
        return 0;
    }
}

int nhmpc_ipopt_set_time_limit(nhmpc_ipopt *s, int wall_clock, double seconds) {
    if (s == nullptr || !(seconds >= 0.0) || !std::isfinite(seconds)) return 0;
    if (s->relaxed != nullptr) nhmpc_ipopt_set_time_limit(s->relaxed, wall_clock, seconds);
    (wall_clock ? s->tnlp->wall_limit : s->tnlp->cpu_limit) = seconds;
    return 1;
}

int nhmpc_ipopt_set_warm_mu_init(nhmpc_ipopt *s, double mu) {
    if (s == nullptr || !(mu > 0.0) || !std::isfinite(mu)) return 0;
    if (s->relaxed != nullptr) nhmpc_ipopt_set_warm_mu_init(s->relaxed, mu);
    s->warm_mu = mu;
    return 1;
}

int nhmpc_ipopt_use_kkt_solver(nhmpc_ipopt *s, int own) {
    if (s == nullptr) return 0;
    if (s->relaxed != nullptr && !nhmpc_ipopt_use_kkt_solver(s->relaxed, own)) return 0;
    try {
        return select_kkt_solver(s, own != 0) ? 1 : 0;
    } catch (...) {
        return 0;
    }
}

int nhmpc_ipopt_set_str(nhmpc_ipopt *s, const char *name, const char *value) {
    if (s == nullptr || name == nullptr || value == nullptr) return 0;
    if (s->relaxed != nullptr && !nhmpc_ipopt_set_str(s->relaxed, name, value)) return 0;
    try {
        return set_option(s, name, value) ? 1 : 0;
    } catch (...) {
        return 0;
    }
}

}  // extern "C"

namespace {

// IPOPT's max_iter for the next solve only (nhmpc_ipopt::max_iter keeps the value last set with
// nhmpc_ipopt_set_int: the caller's, which for one run of a controller's solve is its cap)
bool set_iteration_cap(nhmpc_ipopt *s, int cap) {
    try {
        return set_option(s, "max_iter", cap);
    } catch (...) {
        return false;
    }
}

// The two options that depend on the start, set only where IPOPT would read another value than
// at its last solve (a set costs a search of IPOPT's list, and IPOPT's lookup again).
void set_start_options(nhmpc_ipopt *s, bool warm_duals) {
    static const std::string warm_start = "warm_start_init_point", mu_init = "mu_init", no_prefix;
    const double mu = warm_duals && s->warm_mu > 0.0 ? s->warm_mu : s->cold_mu;
    const OptionMemo::Answer *read = s->memo.find(OptionMemo::kBool, warm_start, no_prefix);
    if (read == nullptr || !read->found || read->boolean != warm_duals)
        set_option(s, warm_start.c_str(), warm_duals ? "yes" : "no");
    read = s->memo.find(OptionMemo::kNumber, mu_init, no_prefix);
    if (read == nullptr || !read->found || read->number != mu) set_option(s, mu_init.c_str(), mu);
}

int solve_once(nhmpc_ipopt *s, double *x, double *mult_g, double *z_l, double *z_u, int warm_duals, double *objective,
               int *iterations, nhmpc_time_checks *checks) {
    *objective = NAN;
    *iterations = 0;
    if (s == nullptr) return Ipopt::Internal_Error;
    CallbackTNLP &t = *s->tnlp;
    t.x = x;
    t.mult_g = mult_g;
    t.z_l = z_l;
    t.z_u = z_u;
    t.objective = NAN;
    t.iterations = 0;
    t.start_clock(checks);
    Ipopt::ApplicationReturnStatus status;
    try {
        std::lock_guard<std::mutex> guard(solve_lock);
        const InsideSolve inside(s);
        set_start_options(s, warm_duals != 0);
        if (!s->solved_once) {
            // the generated pivot order must fit IPOPT's augmented system, else MUMPS
            if (s->own_kkt_solver && !announce_kkt_classes(s->nlp)) select_kkt_solver(s, false);
#ifdef NHMPC_HAVE_KKT_SOLVER
            if (s->own_kkt_solver) LSL_setMA27(nhmpc_kkt_ma27ad, nhmpc_kkt_ma27bd, nhmpc_kkt_ma27cd, nhmpc_kkt_ma27id);
#endif
            status = s->app->OptimizeTNLP(s->tnlp);
            // the sparsity never changes: later solves keep IPOPT's structures and the KKT analysis
            s->solved_once = set_option(s, "warm_start_same_structure", "yes");
        } else {
            status = s->app->ReOptimizeTNLP(s->tnlp);
        }
    } catch (const std::bad_alloc &) {
        status = Ipopt::Insufficient_Memory;
    } catch (...) {
        status = Ipopt::NonIpopt_Exception_Thrown;
    }
    *objective = t.objective;
    *iterations = t.iterations;
    if (t.timed_out) return Ipopt::Maximum_CpuTime_Exceeded;
    return static_cast<int>(status);
}

bool solved(int status) { return status == Ipopt::Solve_Succeeded || status == Ipopt::Solved_To_Acceptable_Level; }

// The rows the relaxed NLP leaves out hold at x, to IPOPT's own bound relaxation (bound_relax_factor).
bool dropped_rows_hold(nhmpc_ipopt *s, const double *x) {
    const int m = s->nlp.m, m_r = s->relaxed->nlp.m;
    std::vector<double> g(static_cast<size_t>(m));
    if (s->nlp.eval_g(s->user, x, g.data()) == 0) return false;
    for (int j = m_r; j < m; ++j) {
        const double lo = s->nlp.g_l[j], hi = s->nlp.g_u[j];
        if (!(g[j] >= lo - 1e-8 * std::fmax(1.0, std::fabs(lo)) && g[j] <= hi + 1e-8 * std::fmax(1.0, std::fabs(hi))))
            return false;
    }
    return true;
}

}  // namespace

extern "C" {

int nhmpc_ipopt_add_relaxed(nhmpc_ipopt *s, const nhmpc_nlp *relaxed) {
    if (s == nullptr || relaxed == nullptr || s->relaxed != nullptr || relaxed->n != s->nlp.n || relaxed->m >= s->nlp.m)
        return 0;
    s->relaxed = nhmpc_ipopt_create(relaxed, s->user);
    return s->relaxed != nullptr ? 1 : 0;
}

int nhmpc_ipopt_set_lazy(nhmpc_ipopt *s, int on) {
    if (s == nullptr || (on != 0 && s->relaxed == nullptr)) return 0;
    s->lazy = on != 0;
    s->rows_needed = false;
    return 1;
}

int nhmpc_ipopt_forget(nhmpc_ipopt *s) {
    if (s == nullptr) return 0;
    s->rows_needed = false;
    try {
        forget_structure(s);
    } catch (...) {
        return 0;
    }
    if (s->relaxed != nullptr) return nhmpc_ipopt_forget(s->relaxed);
    return 1;
}

int nhmpc_ipopt_solve(nhmpc_ipopt *s, double *x, double *mult_g, double *z_l, double *z_u, int warm_duals,
                      double *objective, int *iterations, nhmpc_time_checks *checks) {
    nhmpc_time_checks own_checks;
    if (checks == nullptr) {
        own_checks.origin = own_checks.last_check = nhmpc_wall_time();
        own_checks.longest_gap = 0.0;
        checks = &own_checks;
    }
    if (s == nullptr || !s->lazy || s->relaxed == nullptr)
        return solve_once(s, x, mult_g, z_l, z_u, warm_duals, objective, iterations, checks);
    const size_t n = static_cast<size_t>(s->nlp.n), m = static_cast<size_t>(s->nlp.m), m_r = static_cast<size_t>(s->relaxed->nlp.m);
    int relaxed_iterations = 0;
    double relaxed_callbacks = 0.0;
    const bool tried_relaxed = !s->rows_needed;
    if (tried_relaxed) {
        try {
            std::vector<double> start(x, x + n), duals(mult_g, mult_g + m), lower(z_l, z_l + n), upper(z_u, z_u + n);
            // the relaxed NLP's rows are the first m_r: it reads and writes the first m_r multipliers
            const int status = solve_once(s->relaxed, x, mult_g, z_l, z_u, warm_duals, objective, &relaxed_iterations, checks);
            relaxed_callbacks = s->relaxed->tnlp->callback_seconds;
            if (solved(status) && dropped_rows_hold(s, x)) {
                std::fill(mult_g + m_r, mult_g + m, 0.0);  // the rows are inactive: zero multipliers
                *iterations = relaxed_iterations;
                s->tnlp->callback_seconds = relaxed_callbacks;
                return status;
            }
            if (s->relaxed->tnlp->timed_out) {  // no time left for a second solve
                *iterations = relaxed_iterations;
                s->tnlp->callback_seconds = relaxed_callbacks;
                return status;
            }
            std::copy(start.begin(), start.end(), x);  // solve with the rows, from the same start
            std::copy(duals.begin(), duals.end(), mult_g);
            std::copy(lower.begin(), lower.end(), z_l);
            std::copy(upper.begin(), upper.end(), z_u);
        } catch (...) {
            return Ipopt::Insufficient_Memory;
        }
    }
    // the time and iteration limits hold for the two solves together: the second gets what the
    // first left
    CallbackTNLP &full = *s->tnlp;
    const bool cut_iterations = tried_relaxed && relaxed_iterations > 0;
    if (cut_iterations && !set_iteration_cap(s, std::max(0, s->max_iter - relaxed_iterations))) return Ipopt::Internal_Error;
    // (the wall-clock limit counts from checks->origin for both)
    const double cpu_limit = full.cpu_limit;
    if (tried_relaxed && cpu_limit > 0.0) {
        const double cpu_used = double(std::clock() - s->relaxed->tnlp->cpu_start) / CLOCKS_PER_SEC;
        full.cpu_limit = std::fmax(1e-9, cpu_limit - cpu_used);
    }
    const int status = solve_once(s, x, mult_g, z_l, z_u, warm_duals, objective, iterations, checks);
    full.cpu_limit = cpu_limit;
    if (cut_iterations) set_iteration_cap(s, s->max_iter);
    *iterations += relaxed_iterations;
    s->tnlp->callback_seconds += relaxed_callbacks;
    if (solved(status)) {  // keep the rows while any of their multipliers matters
        double largest = 0.0;
        for (size_t j = m_r; j < m; ++j) largest = std::fmax(largest, std::fabs(mult_g[j]));
        s->rows_needed = largest > 1e-6;
    }
    return status;
}

double nhmpc_ipopt_callback_time(const nhmpc_ipopt *s) { return s == nullptr ? 0.0 : s->tnlp->callback_seconds; }

}  // extern "C"

namespace {

// IPOPT's own definition of a function the adapter supplies in its place, looked up once
// (nullptr if there is none to forward to). Member functions take `this` as their first
// argument, as the Itanium C++ ABI passes it.
template <class Function>
Function ipopt_own(const char *symbol) {
    void *found = dlsym(RTLD_NEXT, symbol);
    Function own = nullptr;
    if (found != nullptr) std::memcpy(&own, &found, sizeof own);  // object to function pointer, as POSIX allows
    return own;
}

}  // namespace

#ifndef NHMPC_KEEP_IPOPT_TIMERS
// IPOPT 3.11 reads the process's CPU and system time (a getrusage system call each) at the
// start and end of every timed task, some twenty times an iteration, for its timing
// statistics and its own max_cpu_time; the adapter enforces the time limits itself and never
// sets IPOPT's. IPOPT calls these through its PLT, so a program that links this adapter
// supplies them in IPOPT's place: inside an nhmpc solve they return 0 (same iterates, about
// 14 % less time per solve, docs/performance.md); anywhere else, in a program that also uses
// IPOPT for its own problems, they forward to IPOPT's, so its max_cpu_time still acts. Weak:
// a program that links IPOPT statically keeps IPOPT's definitions. -DNHMPC_KEEP_IPOPT_TIMERS
// leaves them out.
namespace Ipopt {
__attribute__((weak)) Number CpuTime() {
    static const auto own = ipopt_own<Number (*)()>("_ZN5Ipopt7CpuTimeEv");
    return solving != nullptr || own == nullptr ? 0.0 : own();
}
__attribute__((weak)) Number SysTime() {
    static const auto own = ipopt_own<Number (*)()>("_ZN5Ipopt7SysTimeEv");
    return solving != nullptr || own == nullptr ? 0.0 : own();
}
}  // namespace Ipopt
#endif

#if !defined(NHMPC_KEEP_IPOPT_OPTION_LOOKUPS) && defined(_GLIBCXX_USE_CXX11_ABI) && _GLIBCXX_USE_CXX11_ABI
// IPOPT's option lookups, answered from the running handle's memo (OptionMemo, above) when they
// read its options during its solve, and by IPOPT itself for any other options list or outside
// a solve. The lookups are virtual functions; IPOPT's vtables bind them by name, so a program
// that links this adapter supplies them in IPOPT's place, as it does the timers. Weak: a
// program that links IPOPT statically keeps IPOPT's definitions.
// -DNHMPC_KEEP_IPOPT_OPTION_LOOKUPS leaves them out.
namespace {

template <class Value>
using Lookup = bool (*)(const Ipopt::OptionsList *, const std::string &, Value &, const std::string &);

template <class Value>
bool remembered(const Ipopt::OptionsList *options, Lookup<Value> ipopt, OptionMemo::Kind kind,
                Value OptionMemo::Answer::*field, const std::string &tag, Value &value, const std::string &prefix) {
    if (ipopt == nullptr) throw std::runtime_error("nhmpc: IPOPT's option lookup is not in the process");
    OptionMemo *memo = solving != nullptr && options == Ipopt::GetRawPtr(solving->app->Options()) ? &solving->memo : nullptr;
    if (memo == nullptr) return ipopt(options, tag, value, prefix);
    if (const OptionMemo::Answer *known = memo->find(kind, tag, prefix)) {
        value = known->*field;
        return known->found;
    }
    OptionMemo::Answer answer;
    answer.found = ipopt(options, tag, answer.*field, prefix);  // IPOPT's default when not set
    memo->store(kind, tag, prefix, answer);
    value = answer.*field;
    return answer.found;
}

#define NHMPC_IPOPT_LOOKUP(symbol) "_ZNK5Ipopt11OptionsList" symbol "ERKNSt7__cxx1112basic_stringIcSt11char_traitsIcESaIcEEE"

}  // namespace

namespace Ipopt {
__attribute__((weak)) bool OptionsList::GetStringValue(const std::string &tag, std::string &value,
                                                       const std::string &prefix) const {
    static const auto ipopt = ipopt_own<Lookup<std::string>>(NHMPC_IPOPT_LOOKUP("14GetStringValue") "RS6_S8_");
    return remembered(this, ipopt, OptionMemo::kString, &OptionMemo::Answer::text, tag, value, prefix);
}
__attribute__((weak)) bool OptionsList::GetEnumValue(const std::string &tag, Index &value, const std::string &prefix) const {
    static const auto ipopt = ipopt_own<Lookup<Index>>(NHMPC_IPOPT_LOOKUP("12GetEnumValue") "RiS8_");
    return remembered(this, ipopt, OptionMemo::kEnum, &OptionMemo::Answer::integer, tag, value, prefix);
}
__attribute__((weak)) bool OptionsList::GetBoolValue(const std::string &tag, bool &value, const std::string &prefix) const {
    static const auto ipopt = ipopt_own<Lookup<bool>>(NHMPC_IPOPT_LOOKUP("12GetBoolValue") "RbS8_");
    return remembered(this, ipopt, OptionMemo::kBool, &OptionMemo::Answer::boolean, tag, value, prefix);
}
__attribute__((weak)) bool OptionsList::GetNumericValue(const std::string &tag, Number &value, const std::string &prefix) const {
    static const auto ipopt = ipopt_own<Lookup<Number>>(NHMPC_IPOPT_LOOKUP("15GetNumericValue") "RdS8_");
    return remembered(this, ipopt, OptionMemo::kNumber, &OptionMemo::Answer::number, tag, value, prefix);
}
__attribute__((weak)) bool OptionsList::GetIntegerValue(const std::string &tag, Index &value, const std::string &prefix) const {
    static const auto ipopt = ipopt_own<Lookup<Index>>(NHMPC_IPOPT_LOOKUP("15GetIntegerValue") "RiS8_");
    return remembered(this, ipopt, OptionMemo::kInteger, &OptionMemo::Answer::integer, tag, value, prefix);
}
}  // namespace Ipopt
#undef NHMPC_IPOPT_LOOKUP
#endif
